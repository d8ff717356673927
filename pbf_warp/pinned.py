"""Page-locking host memory that Warp did not allocate, for device-to-host copies that do not stall the host.

A CUDA copy into ordinary (pageable) host memory goes through the driver's staging buffer and returns only when
it is done, at a fraction of the bus speed; into page-locked memory it is a DMA that runs at full speed and
in stream order, while the host goes on. The export's frame slots (pbf_warp.usd_writer, shared memory that the
writer processes map) are ordinary memory, so UsdExporter registers them with the driver (cuMemHostRegister,
CUDA Driver API) when the simulator's arrays are on a CUDA device, and then hands a frame to the writers once
an event recorded after its copy has completed (UsdExporter._submit_pending).

PBF_WARP_EXPORT_PINNED=0 turns this off (copies into pageable memory, each waited for), for comparison.
"""

from __future__ import annotations

import ctypes
import os

PINNED_ENV = "PBF_WARP_EXPORT_PINNED"
_CU_MEMHOSTREGISTER_PORTABLE = 0x01  # page-locked for every CUDA context, not just the current one


def _driver():
    try:
        lib = ctypes.CDLL("libcuda.so.1")  # already loaded by Warp where there is a CUDA device
    except OSError:
        return None
    lib.cuMemHostRegister_v2.restype = ctypes.c_int
    lib.cuMemHostRegister_v2.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_uint]
    lib.cuMemHostUnregister.restype = ctypes.c_int
    lib.cuMemHostUnregister.argtypes = [ctypes.c_void_p]
    return lib


class HostRegistration:
    """``size`` bytes of host memory from ``address`` page-locked for CUDA copies while this object lives
    (``release()`` ends it). ``ok`` is False where the driver refused (or there is none, or the setting is off):
    the memory then stays pageable, which works the same, only slower, and ``reason`` says why."""

    def __init__(self, device, address: int, size: int):
        import warp as wp

        self.device, self.address, self.size = device, int(address), int(size)
        self.ok, self.reason = False, ""
        if os.environ.get(PINNED_ENV, "1").strip() == "0":
            self.reason = f"{PINNED_ENV}=0"
            return
        self._lib = _driver()
        if self._lib is None:
            self.reason = "no CUDA driver library"
            return
        with wp.ScopedDevice(device):  # the device's context current on this thread
            rc = self._lib.cuMemHostRegister_v2(self.address, self.size, _CU_MEMHOSTREGISTER_PORTABLE)
        self.ok = rc == 0
        if not self.ok:
            self.reason = f"cuMemHostRegister returned CUDA error {rc}"

    def release(self):
        """Unlock the memory (before it is unmapped); after every copy into it has completed."""
        if self.ok:
            import warp as wp

            with wp.ScopedDevice(self.device):
                self._lib.cuMemHostUnregister(self.address)
            self.ok = False
