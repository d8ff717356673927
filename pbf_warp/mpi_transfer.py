"""How a distributed run (pbf_warp.distributed) hands its device arrays to MPI: through host buffers, or directly.

Two ways, chosen once at start-up (:func:`mpi_cuda_setting`, :func:`choose_direct`):

* **staged** (the default): the exchange's values are copied from the device array into a host buffer (pinned on
  CUDA), MPI sends and receives host memory, and what arrived is copied back to the device. Works with every MPI.
* **direct**: the device arrays themselves go to MPI (a Warp array exposes DLPack and, on CUDA,
  ``__cuda_array_interface__``, both of which mpi4py 4 accepts as a buffer), with no staging copy. On CUDA that
  needs a CUDA-aware MPI; one without CUDA support fails (or crashes) on the first exchange.

``auto`` picks direct only on a CUDA device whose MPI library says it takes CUDA memory (:func:`mpi_cuda_support`),
else staged. The setting is ``PBF_WARP_MPI_CUDA=auto|staged|direct`` (default auto), or the ``mpi_cuda`` argument
of DistributedSimulator / ``--mpi-cuda`` of ``pbf-warp run --distributed``, which take precedence.

Only the exchanges between the passes of a substep go through here (the ghosts' x* refresh, the bodies' x*
``Allgatherv``): those are the ones repeated several times a substep. The exchange at the start of a substep
(migration and the ghost lists) and the gathers for output select their particles with numpy on the host, so
their buffers are host arrays in either way.
"""

from __future__ import annotations

import ctypes
import os

import numpy as np
import warp as wp

MPI_CUDA_ENV = "PBF_WARP_MPI_CUDA"
MPI_CUDA_MODES = ("auto", "staged", "direct")
_MPIX_GPU_SUPPORT_CUDA = 0  # MPICH's mpi.h: MPIX_GPU_SUPPORT_CUDA


class DistributedError(RuntimeError):
    """A distributed run cannot start here (no MPI, or a scene or setting it does not support)."""


def mpi_cuda_setting(value: str | None = None) -> str:
    """The transfer setting: ``value`` (the ``--mpi-cuda`` flag or the ``mpi_cuda`` argument) if given, else
    PBF_WARP_MPI_CUDA, else "auto". DistributedError naming the flag or the variable for anything else."""
    source = "--mpi-cuda" if value is not None else MPI_CUDA_ENV
    if value is None:
        value = os.environ.get(MPI_CUDA_ENV, "auto")
    setting = str(value).strip().lower()
    if setting not in MPI_CUDA_MODES:
        raise DistributedError(f"{source}={value!r}: expected one of {', '.join(MPI_CUDA_MODES)}")
    return setting


def _loaded_libmpi() -> list:
    """The MPI libraries loaded in this process, as ctypes handles: those mapped into it (Linux: mpi4py loads
    libmpi privately, so its symbols are not global), then the process's global symbols."""
    paths = []
    try:
        with open("/proc/self/maps") as maps:
            for line in maps:  # address, permissions, offset, device, inode, path (if any)
                fields = line.split(maxsplit=5)
                path = fields[5].strip() if len(fields) == 6 else ""
                if os.path.basename(path).startswith("libmpi") and ".so" in path and path not in paths:
                    paths.append(path)
    except OSError:  # not Linux
        pass
    mode = getattr(os, "RTLD_NOLOAD", 0) | getattr(os, "RTLD_LAZY", 1)
    libs = []
    for path in paths:
        try:
            libs.append(ctypes.CDLL(path, mode=mode))  # already loaded: the same handle, nothing new loaded
        except OSError:
            pass
    libs.append(ctypes.CDLL(None))
    return libs


def mpi_cuda_support() -> bool | None:
    """Whether the MPI library mpi4py loaded can take CUDA device memory (call after MPI_Init, which importing
    mpi4py.MPI does): MPICH's ``MPIX_GPU_query_support(MPIX_GPU_SUPPORT_CUDA, &supported)``, else Open MPI's
    ``MPIX_Query_cuda_support()`` (MPICH has both). None if the library offers neither (it cannot tell)."""
    for lib in _loaded_libmpi():
        query = getattr(lib, "MPIX_GPU_query_support", None)
        if query is not None:
            query.restype, query.argtypes = ctypes.c_int, [ctypes.c_int, ctypes.POINTER(ctypes.c_int)]
            supported = ctypes.c_int(0)
            if query(_MPIX_GPU_SUPPORT_CUDA, ctypes.byref(supported)) == 0:
                return bool(supported.value)
        query = getattr(lib, "MPIX_Query_cuda_support", None)
        if query is not None:
            query.restype, query.argtypes = ctypes.c_int, []
            return bool(query())
    return None


def choose_direct(setting: str, device) -> bool:
    """Whether a rank on ``device`` passes its device arrays straight to MPI: setting "direct" always, "staged"
    never, "auto" on a CUDA device whose MPI says it supports CUDA memory."""
    if setting == "auto":
        return bool(device.is_cuda and mpi_cuda_support())
    return setting == "direct"


class Transfer:
    """The buffers of the exchanges of vec3 values [m] between passes, for one rank on ``device``.

    An exchange packs its values into a device array (a kernel), then ``outgoing`` gives MPI something to read
    them from, ``incoming`` something to write the received values into, and ``arrived`` puts those on the device
    array. Staged, the host buffers (``host_buffer``) carry them; direct, the device arrays themselves do.
    """

    def __init__(self, device, direct: bool):
        self.device = device
        self.direct = bool(direct)

    @property
    def name(self) -> str:
        return "direct" if self.direct else "staged"

    def host_buffer(self, count: int):
        """A host buffer for `count` values (pinned for a CUDA device), or None where the exchange goes direct."""
        if self.direct:
            return None
        return wp.zeros(count, dtype=wp.vec3, device="cpu", pinned=self.device.is_cuda)

    def outgoing(self, dev: wp.array, host, count: int):
        """A buffer MPI reads ``dev[:count]`` from, once the device has finished what was launched (the packing,
        and any kernel still reading the arrays MPI is about to write)."""
        if self.direct:
            wp.synchronize_device(self.device)
            return dev[:count]
        if count:
            wp.copy(host, dev, count=count)  # (a count of 0 would copy the whole array)
        wp.synchronize_device(self.device)
        return host.numpy()[:count]

    def incoming(self, dev: wp.array, host):
        """The buffer MPI writes the values received for ``dev`` into."""
        return dev if self.direct else host.numpy()

    def arrived(self, dev: wp.array, host, count: int):
        """After the exchange: ``dev[:count]`` holds the values received (a copy from the host buffer if staged;
        it stays valid until the next ``outgoing`` synchronises the device)."""
        if not self.direct and count:
            wp.copy(dev, host, count=count)

