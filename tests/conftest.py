"""Shared fixtures: short real runs of the paper's three scenarios (3 s, cached per session).

The closed loops are built here from the library's parts exactly as
``docs/paper_scenarios.md`` defines them (independently of the scenario files), with
``t_end = 3 s`` and a 0.05 s output grid, so that plots, the animation and the report are
tested on real results in a few seconds.
"""

from __future__ import annotations

import functools
import os

#: The suite compiles about 200 different JAX programs (one per model structure and engine mode
#: that some test checks), a quarter of its CPU time. XLA's CPU backend compiles them here with
#: optimisation level 1, LLVM's cheaper passes and its older (elemental) loop emitters instead of the
#: MLIR fusion emitters. No change to the floating-point semantics (no fast-math); every test that
#: compares the JAX engine with numpy or scipy checks that, and the DOP853 loop's runs stay bit for
#: bit independent of the batch width (test_dop853's work-queue test, atol 1e-12: the cheaper
#: ``--xla_backend_optimization_level=0`` with the older emitters breaks that, 2e-8 apart, so it is
#: not used). Compile CPU, alternated 3 times in fresh processes, session 8: two Van der Pol DOP853
#: loops (lock-step and work queue) 2.55-2.71 s against 3.07-3.70 with session 7's flags (level 0 and
#: the cheaper LLVM passes), paper-leader's single-run program and run 1.26-1.34 s against 1.87-2.03
#: (its result then equals the one with XLA's defaults, -10.602818687744334 summed, where session 7's
#: flags gave ...831). Only for the tests, and set before JAX starts its backend; an XLA_FLAGS
#: already set (``XLA_FLAGS= make test``: XLA's defaults, as users get them) is left as it is.
#: Subprocesses the tests start inherit it.
TEST_XLA_FLAGS = ("--xla_backend_optimization_level=1 --xla_llvm_disable_expensive_passes=true "
                  "--xla_cpu_use_fusion_emitters=false")
os.environ.setdefault("XLA_FLAGS", TEST_XLA_FLAGS)
#: Every compiled program goes to the persistent compilation cache (jax_engine keeps only those that took
#: over 1 s to compile unless this is set): a second `make test` on the machine (the cache is
#: ``~/.cache/formatrix/jax`` unless $FORMATRIX_JAX_CACHE moves it) loads them all instead of compiling
#: again, including the many that compile in under a second with the flags above. test_dop853.py twice
#: on one fresh cache, loaded machine: 27.5 CPU-s, then 10.9 (the threshold at 1 s: 28.7, then 11.2,
#: 18 of its 25 programs written, a loaded machine's compiles taking over 1 s of wall time); writing
#: the small programs costs nothing measurable in the first run.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from formatrix.agents import OmniRobot  # noqa: E402
from formatrix.closedloop import ClosedLoop  # noqa: E402
from formatrix.controllers import FormationLaw, LeaderControl, OrientationControl, PositionControl  # noqa: E402
from formatrix.couplings import BarrierSpring  # noqa: E402
from formatrix.graph import Graph, complete_graph  # noqa: E402
from formatrix.references import ConstantReference, PaperPath, StackedReference  # noqa: E402
from formatrix.simulation import InitialState, Problem, SolverOptions, simulate  # noqa: E402

from paper_data import G1_EDGES, NAMES, Q0, QD0, ROBOT, SHAPE, VRS  # noqa: E402

SHORT_T_END = 3.0  # [s]


def paper_problem(name: str, *, t_end: float = SHORT_T_END, snapshot_times=()) -> Problem:
    """The paper scenario ``name`` ("paper-leader", "paper-position", "paper-position-no-omega")."""
    robot = OmniRobot(**ROBOT, n=6)
    ori = OrientationControl(inertia=robot.rotational_inertia, KP=16.0, KD=8.0)
    config = {"agents": {"names": list(NAMES), "arm": 0.2}}
    if name == "paper-leader":
        g = Graph(6, G1_EDGES, names=NAMES)
        fl = FormationLaw(graph=g, coupling=BarrierSpring(z_star=1.5, mu=10.0, m=9), damping=20.0)
        ref = StackedReference(parts=(PaperPath(), ConstantReference(value=[np.pi / 3])))
        ext = LeaderControl(graph=g, leader=0, neighbour=1, KPa=20.0, KIa=20.0, reference=ref, target=SHAPE)
        config.update(shape={"positions": SHAPE.tolist()},
                      controller={"type": "leader", "leader": {"agent": "1", "neighbour": "2", "angle_deg": 60.0,
                                                               "reference": {"type": "paper_path"}}})
    else:
        rho = 50.0 if name == "paper-position" else 0.0
        vrs = VRS
        g = complete_graph(6, names=NAMES)
        zs = np.linalg.norm(vrs[g.edges[:, 1]] - vrs[g.edges[:, 0]], axis=1)
        fl = FormationLaw(graph=g, coupling=BarrierSpring(z_star=zs, mu=10.0), damping=20.0)
        ext = PositionControl(shape=vrs, masses=robot.translational_mass, frame_position=PaperPath(), KPs=5.0, KDs=10.0,
                              rho=rho, eps=0.1)
        config.update(shape={"positions": vrs.tolist()},
                      controller={"type": "position", "position": {"rho": rho, "reference": {"type": "paper_path"}}})
    cl = ClosedLoop(plant=robot, formation=fl, external=ext, orientation=ori)
    ini = InitialState(positions=Q0[:, :2], velocities=QD0[:, :2], angles=Q0[:, 2], angular_velocities=QD0[:, 2])
    return Problem(closed_loop=cl, initial=ini, t_end=t_end, solver=SolverOptions(output_dt=0.05),
                   snapshot_times=tuple(snapshot_times), name=name, config=config)


#: Snapshot times of the short runs: paper-leader keeps the paper's default (only 2.5 s lies inside
#: 3 s); the position runs ask for snapshots at 1, 2.5 and 4 s (4 s lies outside).
SHORT_SNAPSHOTS = {"paper-leader": (), "paper-position": (1.0, 2.5, 4.0), "paper-position-no-omega": (1.0, 2.5, 4.0)}


@functools.cache
def short_paper_result(name: str):
    """The 3 s run of the paper scenario ``name``, run once per process at its first use (a worker
    whose tests need only paper-leader's, test_architecture.py's, does not run the other two)."""
    return simulate(paper_problem(name, snapshot_times=SHORT_SNAPSHOTS[name]))


@pytest.fixture(scope="session")
def short_paper_results():
    """``{name: Result}`` of 3 s runs of the paper's three scenarios (:data:`SHORT_SNAPSHOTS`)."""
    return {name: short_paper_result(name) for name in SHORT_SNAPSHOTS}


@pytest.fixture(scope="session")
def leader_result():
    return short_paper_result("paper-leader")


@pytest.fixture(scope="session")
def position_result():
    return short_paper_result("paper-position")


@pytest.fixture(scope="session")
def no_omega_result():
    return short_paper_result("paper-position-no-omega")


#: The test files that take the most CPU time, heaviest first (own + child CPU per file, measured
#: in session 7 of the project on a cold JAX cache: test_engines, test_dop853 and test_paper about
#: 45-55 CPU-s each on the loaded machine, the last of the list about 6). `make test` hands whole
#: files to the xdist workers in collection order (`--dist loadfile --no-loadscope-reorder`);
#: starting with the longest files and ending with the many short ones keeps one worker from
#: finishing a long file alone at the end (longest job first).
HEAVY_FIRST = ("test_paper.py", "test_engines.py", "test_dop853.py", "test_cli.py", "test_batch.py",
               "test_studies.py", "test_fused.py", "test_batching.py", "test_quadrotor.py", "test_diffdrive.py",
               "test_space3d.py", "test_discrete_gradient.py", "test_stiffness.py", "test_study_cli.py",
               "test_ground.py", "test_simulation.py", "test_architecture.py", "test_margins.py", "test_fuzz.py",
               "test_export_c.py", "test_scenarios.py", "test_deployment.py", "test_controller.py", "test_faults.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(HEAVY_FIRST)))    # stable: the rest in order


@pytest.fixture(scope="module")
def client():
    """A real ``distributed.LocalCluster`` of two worker processes (one thread each), per test module:
    the one ``run_study`` starts itself (``studies.execute.local_cluster``).

    Its worker processes (the replacement of a killed one too) are forked from one forkserver that
    has Dask, numpy and pandas imported (Dask's own test setting) instead of spawned as fresh
    interpreters. The server also imports what every task imports first: ``formatrix.studies`` and
    PyRigi (the rigidity check of every leader scenario's build; 0.85 CPU-s an interpreter). A 4-run
    study on the two workers cost them 3.9-4.4 CPU-s, spawned 7.3-7.5 (session 10, loaded machine).
    They are the same worker processes running the same code, started another way."""
    distributed = pytest.importorskip("distributed")
    import multiprocessing
    import multiprocessing.forkserver

    import dask
    from distributed.utils import get_mp_context
    from formatrix.studies.execute import local_cluster

    with dask.config.set({"distributed.worker.multiprocessing-method": "forkserver"}):
        get_mp_context()              # Dask's preload list, set once per process; extended before the server starts
        multiprocessing.get_context("forkserver").set_forkserver_preload(
            ["distributed", "numpy", "pandas", "formatrix.studies", "pyrigi"])
        cluster = local_cluster(2)
        cl = distributed.Client(cluster)
        yield cl
        cl.close()
        cluster.close()
    # the server reaps the workers; stopped and reaped here so that their CPU time counts in this
    # process's children (an orphaned server would take it to init at exit). A private method of
    # the standard library's forkserver: skipped if it is gone (the server then ends at exit).
    stop = getattr(getattr(multiprocessing.forkserver, "_forkserver", None), "_stop", None)
    if stop is not None:
        stop()
