"""Distributed runs over MPI (pbf_warp.distributed): 2 and 3 ranks against the single-rank run, on the CPU and,
where there is a CUDA device, on CUDA (every rank of this host on cuda:0 if it has one GPU: all the device code
paths of a distributed run, exchanges staged through the host).

The MPI runs go through mpiexec in subprocesses (tests/mpi_worker.py, and the command line), once per device and
rank count for the whole module; the single-rank references run here, on the same device. The CPU runs are skipped
only where mpi4py cannot be imported at all; the CUDA runs are skipped without a CUDA device, and fail (not skip)
where there is one but no mpi4py or mpiexec.
"""

import importlib.metadata
import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import (BODY_FRAMES, CUDA, DAM_BREAK_FRAMES, EXACT_FRAMES, dam_break_small, dam_break_stats,
                     floating_balls, narrow_column, oil_water_small, requires_cuda, wide_tank)
from pbf_warp.cli import main
from pbf_warp.decomposition import balanced_bounds, exchange_schedule, halo_depths
from pbf_warp.mpi_transfer import MPI_CUDA_ENV, choose_direct, mpi_cuda_setting
from pbf_warp.simulator import Simulator

HERE = Path(__file__).parent
HAVE_MPI4PY = importlib.util.find_spec("mpi4py") is not None
# with a CUDA device the MPI tests run, and fail without mpi4py: a GPU machine must not pass them by skipping
requires_mpi = pytest.mark.skipif(not HAVE_MPI4PY and not CUDA, reason="mpi4py cannot be imported here")
CPU_RUNS = [pytest.param(("cpu", 2), id="cpu-2"), pytest.param(("cpu", 3), id="cpu-3")]
CUDA_RUNS = [pytest.param(("cuda", 2), id="cuda-2", marks=requires_cuda),
             pytest.param(("cuda", 3), id="cuda-3", marks=requires_cuda)]
DEVICES = ["cpu", pytest.param("cuda", marks=requires_cuda)]


def _mpiexec() -> str:
    """PBF_WARP_MPIEXEC if set, else the mpiexec beside this Python (a venv's), the one the mpich wheel installed
    (from its file list: a venv, --user or --prefix install; or bin/ beside the folder mpi4py was imported from,
    where pip install --target puts the scripts of a PYTHONPATH install), else the first on PATH."""
    assert HAVE_MPI4PY, "mpi4py cannot be imported: pip install 'pbf-warp[mpi]' (mpi4py and the mpich wheel)"
    candidates = [os.environ.get("PBF_WARP_MPIEXEC"), str(Path(sys.executable).parent / "mpiexec")]
    try:
        candidates += [str(f.locate()) for f in importlib.metadata.files("mpich") or () if f.name == "mpiexec"]
    except importlib.metadata.PackageNotFoundError:
        pass
    candidates.append(str(Path(importlib.util.find_spec("mpi4py").origin).parent.parent / "bin" / "mpiexec"))
    candidates.append(shutil.which("mpiexec"))
    found = next((c for c in candidates if c and os.path.isfile(c) and os.access(c, os.X_OK)), None)
    assert found, "mpi4py is installed but no mpiexec was found (pip install 'pbf-warp[mpi]' brings one)"
    return found


def _env(**extra):
    env = dict(os.environ)
    env.setdefault("PBF_WARP_CPU_THREADS", "1")
    env.pop(MPI_CUDA_ENV, None)  # the default (auto) unless a test sets it
    env.update(extra)
    # the checkout under test ahead of any installed pbf_warp, also for runs whose cwd is elsewhere; the rest of
    # PYTHONPATH (where warp, mpi4py, usd may be installed) kept
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), str(HERE.parent), env.get("PYTHONPATH", "")])
    return env


def mpirun(ranks: int, *args, cwd=None, timeout=180, env=None):
    mpiexec = _mpiexec()
    # MPICH's hydra: every rank on this host, started by fork and reached through localhost (no ssh, no name
    # lookup of the host: a machine without network runs it the same; fine as root)
    local = ["-launcher", "fork", "-hosts", "localhost"] if (Path(mpiexec).parent / "mpiexec.hydra").exists() else []
    return subprocess.run([mpiexec, *local, "-n", str(ranks), sys.executable, *args], capture_output=True, text=True,
                          env=_env(**(env or {})), cwd=cwd, timeout=timeout)


# -- without MPI


def test_schedule_depths():
    """The halo depth a substep needs: 2 iterations + 3 passes read their neighbours (the warm delta p, and
    vorticity and confinement/XSPH at the end), each spoiling one layer h; refreshing x* after every delta p pass
    brings it down to 3 (the two velocity passes after the last lambda)."""
    hooks = 4 + 1  # the warm pass and 4 iterations
    assert halo_depths(4, True, True, [False] * hooks) == 2 * 4 + 3
    assert halo_depths(6, False, False, [False] * 6) == 2 * 6 + 2
    assert halo_depths(4, True, True, [True] * hooks) == 3
    assert exchange_schedule(4, True, True, 11) == [False] * hooks
    assert exchange_schedule(4, True, True, 3) == [True] * hooks
    four = exchange_schedule(4, True, True, 4)
    assert 0 < sum(four) < hooks and halo_depths(4, True, True, four) <= 4
    with pytest.raises(ValueError, match="at least 3 h"):
        exchange_schedule(4, True, True, 2)
    # with rigid bodies the gradient correction, measured once on the predicted x*, is read by every delta p pass
    assert halo_depths(4, True, True, [False] * hooks, corrected=True) == 2 * 4 + 4
    assert halo_depths(4, True, True, [True] * hooks, corrected=True) == 3


def test_balanced_bounds():
    """Cuts on bin edges with exact counts; a lattice plane (one bin) is never split."""
    hist = np.zeros(100, np.int64)
    hist[[10, 20, 30, 40]] = 50
    bounds, counts = balanced_bounds(hist, 0.0, 1.0, 2)
    assert counts.tolist() == [100, 100] and 0.21 <= bounds[0] <= 0.30
    bounds, counts = balanced_bounds(hist, 0.0, 1.0, 3)
    assert counts.sum() == 200 and counts.max() == 100 and np.all(np.diff(bounds) >= 0)


@pytest.mark.parametrize("scene_name, several", [("oil_water", True), ("dam_break", False)])
def test_a_rank_counts_the_whole_scenes_materials_in_its_memory_check(monkeypatch, scene_name, several):
    # a rank's slots start as placeholders of material 0; its memory check before allocation must still count
    # what the several-material passes keep (memory.SEVERAL_MATERIAL_BYTES) when the scene has several
    from pbf_warp import distributed, memory
    from pbf_warp.scene import load_scene

    seen = []
    real = memory.check_memory
    monkeypatch.setattr(memory, "check_memory", lambda *a, **k: seen.append(k["several_materials"]) or real(*a, **k))
    scene = load_scene(scene_name)
    m = distributed._RankModel(scene, "cpu", lambda x: len(x) // 2)
    assert seen == [several] and m.multiphase == several and m.particles.multiphase == int(several)
    seen.clear()  # a rank grown later keeps the decision it is given
    assert distributed._RankModel(scene, "cpu", 100, multiphase=several).multiphase == several and seen == [several]


def test_distributed_without_mpi(monkeypatch, capsys, tmp_path):
    """--distributed where mpi4py cannot be imported: one line naming what is missing, exit 2."""
    monkeypatch.setitem(sys.modules, "mpi4py", None)
    code = main(["run", "dam_break", "--distributed", "--frames", "1", "--out", str(tmp_path / "d.usd")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "mpi4py" in err and "Traceback" not in err
    assert not (tmp_path / "d.usd").exists()


def test_distributed_bad_use(capsys):
    for argv in (["run", "dam_break", "--distributed", "--device", "cuda:1"],
                 ["run", "dam_break", "--distributed", "--preview"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "--distributed" in err


def test_mpi_cuda_setting(monkeypatch):
    """PBF_WARP_MPI_CUDA picks how the exchanges reach MPI (auto by default); the flag / argument wins over it;
    staged and direct are taken as they are, auto goes direct only on a CUDA device with a CUDA-aware MPI."""
    import warp as wp

    monkeypatch.delenv(MPI_CUDA_ENV, raising=False)
    assert mpi_cuda_setting() == "auto"
    for value, setting in (("staged", "staged"), ("direct", "direct"), (" Direct ", "direct"), ("auto", "auto")):
        monkeypatch.setenv(MPI_CUDA_ENV, value)
        assert mpi_cuda_setting() == setting
    assert mpi_cuda_setting("staged") == "staged"  # the flag over the variable (direct here)
    cpu = wp.get_device("cpu")
    assert choose_direct("direct", cpu) and not choose_direct("staged", cpu) and not choose_direct("auto", cpu)


def test_mpi_cuda_bad_values(monkeypatch, capsys):
    """A bad PBF_WARP_MPI_CUDA or --mpi-cuda: one line naming the variable or the flag, exit 2, before MPI starts;
    --mpi-cuda without --distributed too."""
    from pbf_warp.mpi_transfer import DistributedError

    monkeypatch.setenv(MPI_CUDA_ENV, "gpu")
    with pytest.raises(DistributedError, match=f"^{MPI_CUDA_ENV}='gpu': expected one of auto, staged, direct$"):
        mpi_cuda_setting()
    for argv, name in ((["run", "dam_break", "--distributed", "--mpi-cuda", "gpu"], "--mpi-cuda"),
                       (["run", "dam_break", "--mpi-cuda", "staged", "--frames", "0"], "--mpi-cuda")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and name in err and "Traceback" not in err


@requires_mpi
def test_mpi_cuda_bad_variable_under_mpiexec(tmp_path):
    """mpiexec -n 2 pbf-warp run --distributed with PBF_WARP_MPI_CUDA=gpu: exit 2, one line naming the variable
    (rank 0's; the other rank leaves quietly), nothing written."""
    r = mpirun(2, "-m", "pbf_warp.cli", "run", "dam_break", "--distributed", "--frames", "1", "--out",
               str(tmp_path / "d.usd"), cwd=tmp_path, env={MPI_CUDA_ENV: "gpu"})
    err = r.stderr.strip()
    assert r.returncode == 2, err[-3000:]
    assert len(err.splitlines()) == 1 and MPI_CUDA_ENV in err and "Traceback" not in err, err
    assert not (tmp_path / "d.usd").exists()


# -- 2 and 3 ranks: on the CPU, and on CUDA where there is a device


_CACHE: dict = {}


@pytest.fixture(scope="module", params=CPU_RUNS + CUDA_RUNS)
def case(request):
    """(device, ranks) of a distributed run compared with the single-rank run on the same device."""
    return request.param


def _references(device: str) -> dict:
    """Single-rank runs on device: the wide tank and oil and water after EXACT_FRAMES frames, the dam break's
    statistics frame by frame, the floating balls and the narrow column after BODY_FRAMES frames. They also compile
    the kernels into Warp's cache before the ranks start (and the distributed module's)."""
    key = ("references", device)
    if key in _CACHE:
        return _CACHE[key]
    import warp as wp

    from pbf_warp.kernels import distributed as kernels

    wp.load_module(kernels, device=device)
    sim = Simulator(wide_tank(), device)
    for _ in range(EXACT_FRAMES):
        sim.step()
    oil = Simulator(oil_water_small(), device)
    for _ in range(EXACT_FRAMES):
        oil.step()
    scene = dam_break_small()
    dam = Simulator(scene, device)
    stats = []
    for _ in range(DAM_BREAK_FRAMES):
        dam.step()
        stats.append(dam_break_stats(dam.positions(), dam.densities(), scene))
    balls, column = Simulator(floating_balls(), device), Simulator(narrow_column(), device)
    for _ in range(BODY_FRAMES):
        balls.step()
        column.step()
    _CACHE[key] = {"wide_x": sim.positions(), "oil_x": oil.positions(), "stats": np.array(stats),
                   "count": dam.particle_count, "balls_x": balls.positions(), "balls_ids": balls.body_ids(),
                   "balls_transforms": balls.body_transforms(), "balls_rest_centre": balls.body_rest_centers(),
                   "column_x": column.positions(), "column_centre": column.body_transforms()[0]}
    return _CACHE[key]


def _worker(tmp_path_factory, device: str, ranks: int, *parts: str, mpi_cuda: str | None = None) -> dict:
    """tests/mpi_worker.py under mpiexec (after the references on that device, which compiled the kernels)."""
    key = ("worker", device, ranks, parts, mpi_cuda)
    if key not in _CACHE:
        _references(device)
        out = tmp_path_factory.mktemp("mpi") / f"dist_{device}_{ranks}.npz"
        r = mpirun(ranks, str(HERE / "mpi_worker.py"), str(out), device, *parts,
                   env={MPI_CUDA_ENV: mpi_cuda} if mpi_cuda else None)
        assert r.returncode == 0, r.stderr[-3000:]
        _CACHE[key] = dict(np.load(out))
    return _CACHE[key]


@pytest.fixture(scope="module")
def references(case):
    return _references(case[0])


@pytest.fixture(scope="module")
def distributed(tmp_path_factory, case):
    return _worker(tmp_path_factory, *case)


@requires_mpi
def test_ranks_on_their_devices(distributed, case):
    """Rank k runs on cuda:k % GPUs (so several share cuda:0 on a one-GPU host) or on the CPU; by default (auto)
    the exchanges are staged through the host, since the MPI here (the mpich wheel, built without GPU support)
    says it takes no CUDA memory: the query found the library's answer rather than guessing."""
    device, ranks = case
    if device == "cuda":
        import warp as wp

        gpus = wp.get_cuda_device_count()
        assert distributed["devices"].tolist() == [f"cuda:{k % gpus}" for k in range(ranks)]
    else:
        assert distributed["devices"].tolist() == ["cpu"] * ranks
    support, library = int(distributed["mpi_cuda_support"]), str(distributed["mpi_library"])
    print(f"{device}, {ranks} ranks: MPIX CUDA support query {support}; {library.splitlines()[0]}")
    assert support in (0, 1)  # MPICH and Open MPI both answer
    if "MPICH" in library and "--with-cuda" not in library:
        assert support == 0
    expected = "direct" if device == "cuda" and support == 1 else "staged"
    assert distributed["transfers"].tolist() == [expected] * ranks


@requires_mpi
def test_particle_count_conserved(distributed, references):
    """Through every migration and rebalance, the ranks own exactly the scene's particles: the ids gathered each
    frame are 0 .. N-1, each once, and the owned counts sum to N."""
    run = distributed
    assert run["migrations"] > 100 and run["rebalances"] >= 1  # particles did cross the borders
    assert run["ids_ok"].all() and len(run["ids_ok"]) == DAM_BREAK_FRAMES
    assert np.all(run["owned"].sum(axis=1) == references["count"])
    assert np.all(run["owned"] > 0)
    # rebalanced as the column spreads (left alone, the first cut at 0.07 m would end with one rank owning almost all)
    imbalance = run["owned"].max(axis=1) / run["owned"].mean(axis=1)
    assert np.median(imbalance) < 1.2, imbalance


@requires_mpi
def test_matches_single_rank_to_rounding(distributed, references, case):
    """Over a frame the distributed run is the single-rank one up to float rounding (the neighbour sums run in
    another order), on a tank wide enough that each rank holds only part of it; without refreshing the ghosts
    between passes (a halo too shallow for the substep) the same comparison fails. The ranks start without spare
    particle slots, so their arrays are reallocated on the way."""
    run, ref = distributed, references["wide_x"]
    assert np.array_equal(run["exact_id"], np.arange(len(ref)))
    assert np.all(run["exact_ghosts"] < 0.7 * len(ref))  # no rank holds the whole tank
    assert run["exact_grown"] > 0  # and the ranks' arrays grew on the way (no spare slots to start with)
    exact = np.abs(run["exact_x"] - ref).max()
    stale = np.abs(run["norefresh_x"] - ref).max()
    print(f"{case}: wide tank within {exact:.2e} m of the single-rank run, without refreshes {stale:.2e} m")
    assert exact < 2e-6, exact  # [m]; h = 4 cm
    assert stale > 5e-6, stale


@requires_mpi
def test_two_densities_match_single_rank(distributed, references):
    """Oil and water (the multiphase solve, per-particle masses carried by migration) over a frame: the single-rank
    run up to float rounding."""
    run, ref = distributed, references["oil_x"]
    assert np.array_equal(run["oil_id"], np.arange(len(ref)))
    assert np.abs(run["oil_x"] - ref).max() < 2e-6  # [m]; h = 3.2 cm


@requires_mpi
def test_dam_break_matches_single_rank(distributed, references, case):
    """The dam break (r = 8 mm) up to the far wall: surge front, mean density and density error
    mean |rho / rho0 - 1| within 1 % of the single-rank run's at every frame."""
    d, s = distributed["stats"], references["stats"]
    assert d.shape == s.shape
    print(f"{case}: dam break front within {np.abs(d[:, 0] / s[:, 0] - 1.0).max():.2e}, mean density within "
          f"{np.abs(d[:, 1] / s[:, 1] - 1.0).max():.2e}, density error within {np.abs(d[:, 2] - s[:, 2]).max():.2e}")
    assert np.all(np.abs(d[:, 0] / s[:, 0] - 1.0) < 0.01)  # front [m]
    assert np.all(np.abs(d[:, 1] / s[:, 1] - 1.0) < 0.01)  # mean density / rho0
    assert np.all(np.abs(d[:, 2] - s[:, 2]) < 0.01)  # density error, within 1 % of rho0
    assert s[-1, 0] > 2.5 * s[0, 0] * 0.99  # the front did travel (from 0.146 m towards 0.584 m)


@requires_mpi
@pytest.mark.parametrize("device", DEVICES)
def test_distributed_stage_opens_like_single_rank(tmp_path, device):
    """mpiexec -n 2 pbf-warp run dam_break --distributed writes one stage with the single-rank stage's prims,
    every particle with its id, and positions close to the single-rank run's (on the same device)."""
    from pxr import Usd, UsdGeom

    references = _references(device)
    args = ["run", "dam_break", "--set", "particles.radius=0.008", "--frames", "3", "--quiet", "--device", device]
    r = mpirun(2, "-m", "pbf_warp.cli", *args, "--distributed", "--out", str(tmp_path / "d.usd"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert main([*args, "--out", str(tmp_path / "s.usd")]) == 0
    dist, single = Usd.Stage.Open(str(tmp_path / "d.usd")), Usd.Stage.Open(str(tmp_path / "s.usd"))
    paths = lambda st: sorted(str(p.GetPath()) for p in st.Traverse())  # noqa: E731
    assert paths(dist) == paths(single)
    assert (dist.GetStartTimeCode(), dist.GetEndTimeCode()) == (single.GetStartTimeCode(), single.GetEndTimeCode())
    pd, ps = (UsdGeom.Points(st.GetPrimAtPath("/World/Fluid")) for st in (dist, single))
    n = references["count"]
    assert np.array_equal(np.asarray(pd.GetIdsAttr().Get()), np.arange(n))
    for t in (0, 3):
        xd, xs = (np.asarray(p.GetPointsAttr().Get(t)) for p in (pd, ps))
        assert xd.shape == (n, 3)
        assert np.abs(xd - xs).max() < 1e-4  # [m], r = 8 mm
    names = lambda p: sorted(a.GetName() for a in p.GetPrim().GetAttributes())  # noqa: E731
    assert names(pd) == names(ps)
    for name in ("primvars:materialId", "widths", "primvars:displayColor"):
        assert np.array_equal(np.asarray(pd.GetPrim().GetAttribute(name).Get(3)),
                              np.asarray(ps.GetPrim().GetAttribute(name).Get(3)))
    assert len(pd.GetPrim().GetAttribute("primvars:density").Get(3)) == n


@requires_mpi
def test_bodies_across_ranks_match_single_rank(distributed, references, case):
    """Styrofoam balls thrown into a water layer, a rank border through a ball (2 ranks: the middle one; 3 ranks:
    the outer two), over BODY_FRAMES frames: every particle, each body's centre of mass and rotation are the
    single-rank run's up to float rounding, and no particle is lost or duplicated. Without goal positions for a
    body's ghosts (the control) the straddling balls come out 100 times as far off."""
    run, ranks = distributed, case[1]
    ids, (centre, quat) = references["balls_ids"], references["balls_transforms"]
    straddling = run["body_owners"] >= 2
    assert straddling.sum() == (1 if ranks == 2 else 2), run["body_owners"]
    assert np.array_equal(run["body_ids"], ids) and np.array_equal(run["body_id"], np.arange(len(ids)))
    assert np.all(run["body_owned"].sum(axis=1) == len(ids)) and np.all(run["body_owned"] > 0)
    if ranks == 3:  # reallocated on the way (the bodies' copy survives it); with 2 ranks the held counts have not
        # exceeded the first allocation since the spheres' lattice is tilted (pbf_warp.model SPHERE_LATTICE_UP)
        assert run["body_grown"] > 0
    np.testing.assert_array_equal(run["body_rest_centre"], references["balls_rest_centre"])
    err = np.abs(run["body_x"] - references["balls_x"])
    control = np.abs(run["body_noghost_x"] - references["balls_x"])
    worst = max(control[ids == b].max() for b in np.nonzero(straddling)[0])
    print(f"{case}: body particles within {err.max():.2e} m of the single-rank run, the control {worst:.2e} m; "
          f"centres within {np.abs(run['body_centre'] - centre).max():.2e} m, quaternions "
          f"{np.abs(run['body_quat'] - quat).max():.2e}")
    # [m]; r = 1 cm, h = 4 cm. Measured on the CPU after 2 frames: 1.8e-7 (2 ranks) and 1.1e-6 m (3 ranks) on the
    # tilted sphere lattice, the control 4.7e-4 and 1.2e-3 m; before it 1.0e-5 and 2.9e-6 m (the control 9.7e-4 and
    # 3.8e-4 m): rounding, amplified by the straddling ball's rotation, stays at least 10 times below a missing goal
    # position
    assert err.max() < 3e-5, err.max()
    assert np.abs(run["body_centre"] - centre).max() < 5e-6
    assert np.abs(run["body_quat"] - quat).max() < 2e-4  # (x, y, z, w) [-]
    assert worst > 1e-4, worst


@requires_mpi
def test_bodies_across_ranks_stay_rigid(distributed):
    """Every body's particles keep their distances (the whole body matched to one transform on every rank), and
    the exported transform carries each body particle from its rest offset to where it is."""
    run = distributed
    ids, x0, x = run["body_ids"], run["body_x0"], run["body_x"]
    for b in range(len(run["body_centre"])):
        p0, p = x0[ids == b].astype(np.float64), x[ids == b].astype(np.float64)
        d0 = np.linalg.norm(p0[:, None] - p0[None], axis=-1)
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        assert np.abs(d - d0).max() < 1e-6  # [m]
        qv, w = run["body_quat"][b, :3].astype(np.float64), float(run["body_quat"][b, 3])
        rest = p0 - run["body_rest_centre"][b]
        rotated = rest + 2.0 * np.cross(qv, np.cross(qv, rest) + w * rest)
        np.testing.assert_allclose(p, run["body_centre"][b] + rotated, atol=1e-6)


@requires_mpi
@pytest.mark.parametrize("device", DEVICES)
def test_bodies_with_a_rank_without_particles(tmp_path_factory, device):
    """3 ranks on the narrow column: the middle rank owns nothing but takes part in every exchange and matching
    (no deadlock), and the box across the other two ends where the single-rank run puts it."""
    run, references = _worker(tmp_path_factory, device, 3), _references(device)
    assert sorted(run["idle_owned"].tolist())[0] == 0 and np.all(np.sort(run["idle_owned"])[1:] > 0)
    assert np.abs(run["idle_x"] - references["column_x"]).max() < 1e-6  # [m]; r = 1 cm
    assert np.abs(run["idle_centre"] - references["column_centre"]).max() < 1e-6


@requires_mpi
def test_direct_transfers_match_staged_bitwise(tmp_path_factory):
    """PBF_WARP_MPI_CUDA=direct on the CPU: the exchanges between passes hand the device arrays (Warp's, through
    DLPack) to MPI instead of copying through the host buffers, and every particle and body ends bitwise where the
    staged run puts it (the same values moved another way), bodies and the x* refreshes, with arrays growing on
    the way and, on 3 ranks, a rank that holds nothing."""
    for ranks, parts in ((2, ("bodies", "exact")), (3, ("idle",))):
        staged = _worker(tmp_path_factory, "cpu", ranks)
        direct = _worker(tmp_path_factory, "cpu", ranks, *parts, mpi_cuda="direct")
        assert direct["transfers"].tolist() == ["direct"] * ranks and staged["transfers"].tolist() == ["staged"] * ranks
        keys = [k for k in direct if k.split("_")[0] in ("body", "exact", "norefresh", "idle")]
        assert len(keys) >= (10 if ranks == 2 else 3)
        for k in keys:
            assert np.array_equal(direct[k], staged[k]), k


@requires_mpi
@pytest.mark.parametrize("device", DEVICES)
def test_distributed_stage_with_bodies(tmp_path, device):
    """mpiexec -n 2 pbf-warp run styrofoam --distributed (a ball on the rank border): the stage's body Xforms,
    their material and rest centre, and the particles' body ids are the single-rank stage's; the transforms at
    every frame to float rounding."""
    from pxr import Usd, UsdGeom

    args = ["run", "styrofoam", "--set", "particles.radius=0.008", "--frames", "6", "--quiet", "--device", device]
    r = mpirun(2, "-m", "pbf_warp.cli", *args, "--distributed", "--out", str(tmp_path / "d.usd"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert main([*args, "--out", str(tmp_path / "s.usd")]) == 0
    dist, single = Usd.Stage.Open(str(tmp_path / "d.usd")), Usd.Stage.Open(str(tmp_path / "s.usd"))
    assert sorted(str(p.GetPath()) for p in dist.Traverse()) == sorted(str(p.GetPath()) for p in single.Traverse())
    body_id = [np.asarray(UsdGeom.PrimvarsAPI(st.GetPrimAtPath("/World/Fluid")).GetPrimvar("bodyId").Get())
               for st in (dist, single)]
    assert np.array_equal(*body_id) and body_id[0].max() == 3
    turned, fell = [], []
    for b in range(4):
        xd, xs = (UsdGeom.Xformable(st.GetPrimAtPath(f"/World/Bodies/body_{b:03d}")) for st in (dist, single))
        for key in ("material", "restCenter"):
            assert xd.GetPrim().GetCustomDataByKey(key) == xs.GetPrim().GetCustomDataByKey(key)
        # the ops' own values (a matrix made from a quatf near the identity is far less precise than the quatf)
        samples = lambda x, op: [x.GetPrim().GetAttribute(op).Get(t) for t in range(7)]  # noqa: E731
        td, ts = (np.array([list(v) for v in samples(x, "xformOp:translate")]) for x in (xd, xs))
        qd, qs = (np.array([[q.GetReal(), *q.GetImaginary()] for q in samples(x, "xformOp:orient")]) for x in (xd, xs))
        print(f"{device}: body {b} translate within {np.abs(td - ts).max():.2e} m, orient {np.abs(qd - qs).max():.2e}")
        assert np.abs(td - ts).max() < 2e-6  # [m]; r = 8 mm
        assert np.abs(qd - qs).max() < 1e-4  # [-]
        turned.append(2 * np.abs(qs[-1, 1:]).max())  # a lower bound of the angle turned [rad]
        fell.append(ts[0, 1] - ts[-1, 1])  # [m]
    # not a trivial comparison: every body fell 3 cm or more, and the ball on the border hit the water and turned
    # by more than half a radian (1 rad here)
    assert turned[1] > 0.5 and min(fell) > 0.03, (turned, fell)


@requires_mpi
def test_distributed_checkpoint_and_resume(tmp_path):
    """run --distributed --checkpoint-every: rank 0 saves what it gathered (the stage's frame exactly, in id
    order); --resume --distributed continues it on another number of ranks, and a single-rank --resume from the
    checkpoint that run left goes on from there: the frames after each resume are the uninterrupted run's up to
    float rounding."""
    from pxr import Usd, UsdGeom

    from pbf_warp import checkpoint

    args = ["run", "dam_break", "--set", "particles.radius=0.008", "--quiet", "--distributed"]
    r = mpirun(2, "-m", "pbf_warp.cli", *args, "--frames", "4", "--checkpoint-every", "2", "--out", "a.usd",
               cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    _, data = checkpoint.load(checkpoint.checkpoint_path(tmp_path / "a.usd"))
    stage = Usd.Stage.Open(str(tmp_path / "a.usd"))
    points = UsdGeom.Points(stage.GetPrimAtPath("/World/Fluid"))
    assert int(data["frame"]) == 4 and int(data["end_frame"]) == 4 and int(data["every"]) == 2
    assert np.array_equal(data["particle_x"], np.asarray(points.GetPointsAttr().Get(4)))
    assert np.array_equal(data["particle_v"], np.asarray(points.GetVelocitiesAttr().Get(4)))
    assert np.all(np.isfinite(data["lam_acc"])) and np.abs(data["lam_acc"]).max() > 0  # the warm start carried
    del points, stage
    r = mpirun(3, "-m", "pbf_warp.cli", "run", "--resume", "a.usd", "--distributed", "--frames", "6", "--quiet",
               cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    r = mpirun(2, "-m", "pbf_warp.cli", *args, "--frames", "6", "--out", "b.usd", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    resumed, straight = (Usd.Stage.Open(str(tmp_path / name)) for name in ("a.usd", "b.usd"))
    assert resumed.GetEndTimeCode() == straight.GetEndTimeCode() == 6
    pa, pb = (UsdGeom.Points(st.GetPrimAtPath("/World/Fluid")) for st in (resumed, straight))
    for t in range(7):
        xa, xb = (np.asarray(p.GetPointsAttr().Get(t)) for p in (pa, pb))
        assert np.abs(xa - xb).max() <= (0.0 if t <= 4 else 1e-5), t  # [m]; r = 8 mm; the same run up to frame 4
    _, data = checkpoint.load(checkpoint.checkpoint_path(tmp_path / "a.usd"))
    assert int(data["frame"]) == 6
    del pa, pb, resumed, straight
    # the same checkpoint resumes a single-rank run: its first frame is the distributed run's up to rounding
    assert main(["run", "--resume", str(tmp_path / "a.usd"), "--frames", "7", "--quiet"]) == 0
    r = mpirun(2, "-m", "pbf_warp.cli", *args, "--frames", "7", "--out", "c.usd", "--force", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    stages = [Usd.Stage.Open(str(tmp_path / name)) for name in ("a.usd", "c.usd")]
    x7 = [np.asarray(UsdGeom.Points(st.GetPrimAtPath("/World/Fluid")).GetPointsAttr().Get(7)) for st in stages]
    assert np.abs(x7[0] - x7[1]).max() < 1e-5
