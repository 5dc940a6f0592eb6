"""Shared fixtures: the paper robot, the m = 2 test robot arm7, and the independent oracle.

The oracle builds M and J with Pinocchio from the same URDF text and evaluates eqs. 8-17 of
the paper literally with NumPy/SciPy (no racjax code involved).
"""

import atexit
import os
import shutil
import tempfile
from pathlib import Path
from types import SimpleNamespace

# keep hypothesis' caches out of the repository
os.environ.setdefault(
    "HYPOTHESIS_STORAGE_DIRECTORY", os.path.join(tempfile.gettempdir(), "racjax-hypothesis")
)

# the same XLA workaround as racjax/__init__.py, before anything starts JAX's backend
if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false"
    ).strip()
# One persistent compilation cache per test run, never the user's: a fresh directory made by
# the first pytest process (the xdist controller, or the only process with -n 0) and inherited
# through the environment by its workers and by the subprocesses that tests start (CLI runs,
# Dask workers), so that a program one of them compiled is loaded, not compiled again, by the
# others (loaded programs are the compiled ones: results are bitwise the same). The process
# that made it removes it at exit. A RACJAX_JAX_CACHE already set (e.g. "off") is kept.
if "RACJAX_JAX_CACHE" not in os.environ:
    _RUN_CACHE = tempfile.mkdtemp(prefix="racjax-test-xla-cache-")
    os.environ["RACJAX_JAX_CACHE"] = _RUN_CACHE
    atexit.register(shutil.rmtree, _RUN_CACHE, True)

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)


#: XLA option of the quick tier: no LLVM optimisation passes on the compiled programs
QUICK_TIER_XLA_FLAG = "--xla_backend_optimization_level=0"


#: most pytest-xdist workers of ``-n auto`` (pyproject addopts): each worker holds its own
#: compiled programs and fixtures (~1-2 GB), and past a few workers compilation of the shared
#: fixtures repeated per worker outweighs the gain
MAX_TEST_WORKERS = 4


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: one worker per CPU this process may use, at most MAX_TEST_WORKERS; none
    (everything in this process) on one CPU."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = os.cpu_count() or 1
    return 0 if cpus < 2 else min(cpus, MAX_TEST_WORKERS)


def pytest_configure(config):
    # The quick tier (the default mark expression, 'not slow') spends most of its time
    # compiling; without LLVM's optimisation passes it needs about a quarter less CPU (measured:
    # 304 s instead of 391 s of user time on this project's 2-core machine). Results then
    # differ from optimised programs in the last bits (e.g. FMA contraction), which the tests'
    # tolerances allow; the slow tier (-m slow) compiles as users do. Set before any test
    # module starts JAX's backend; subprocesses (CLI runs, Dask workers) inherit it.
    flags = os.environ.get("XLA_FLAGS", "")
    if (config.option.markexpr or "").strip() == "not slow" and "optimization_level" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {QUICK_TIER_XLA_FLAG}".strip()


def _memory_map_count() -> int:
    """Memory mappings of this process (Linux; 0 elsewhere)."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


def _memory_map_limit() -> int:
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 65530


@pytest.fixture(autouse=True)
def _release_compiled_programs():
    """Drop JAX's compiled programs when this process nears the kernel's memory-map limit.

    Every program XLA:CPU compiles keeps a few memory mappings of its machine code (about 3 for
    a small one) until JAX's caches drop it. One pytest process of the slow tier compiles
    thousands of programs and passed vm.max_map_count (65530), where LLVM's next mapping fails
    and XLA segfaults inside a compile. Past half the limit the caches are cleared (the next
    tests recompile what they need); below it nothing changes.
    """
    yield
    if _memory_map_count() > _memory_map_limit() // 2:
        import gc

        jax.clear_caches()
        gc.collect()


DATA = Path(__file__).parent / "data"
ARM7_URDF = DATA / "arm7_base2.urdf"
#: passive parameters of tests/data/arm7_base2.urdf (stiffness N m/rad, damping N m s/rad)
ARM7_PASSIVE = {"waist": (3.0e4, 2.0), "tilt": (5.0e4, 3.0)}


@pytest.fixture(scope="session")
def paper():
    import racjax

    return racjax.paper_robot()


@pytest.fixture(scope="session")
def arm7():
    """7-joint arm on a 2-joint flexible base (m = 2), tests/data/arm7_base2.urdf."""
    import racjax

    return racjax.load_urdf(ARM7_URDF, passive=ARM7_PASSIVE, tip="tip")


@pytest.fixture(scope="session")
def base2(paper):
    """The paper's arm on a 2-joint flexible base: waist (z) then a massive tilt joint (x)
    with a non-zero equilibrium; m = 2."""
    import racjax

    text = paper.urdf
    old = '<joint name="shoulder_x" type="continuous">\n    <parent link="torso"/>'
    assert old in text
    extra = """<joint name="tilt" type="revolute">
    <parent link="torso"/>
    <child link="girdle"/>
    <origin xyz="0.05 0.01 0.1" rpy="0 0 0.2"/>
    <axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="0" velocity="0"/>
  </joint>
  <link name="girdle">
    <inertial>
      <origin xyz="0.08 0 0.05" rpy="0 0 0"/>
      <mass value="4.0"/>
      <inertia ixx="0.02" ixy="0.001" ixz="0" iyy="0.03" iyz="0" izz="0.025"/>
    </inertial>
  </link>
  <joint name="shoulder_x" type="continuous">
    <parent link="girdle"/>"""
    text = text.replace(old, extra)
    robot = racjax.parse_urdf(text, passive={"waist": (3.0e4, 2.0), "tilt": (5.0e4, 3.0, 0.05)})
    assert robot.num_passive == 2 and len(robot.arm_joints) == 4
    return robot


# -- the independent oracle ------------------------------------------------------------------
def _pin_M_J(robot, q):
    """(M (N, N), J (3, N)) by Pinocchio at racjax configuration q (N,), racjax joint order."""
    import pinocchio as pin

    model = pin.buildModelFromXML(robot.urdf)
    data = model.createData()
    qp = np.zeros(model.nq)
    for k, name in enumerate(robot.joint_names):
        jm = model.joints[model.getJointId(name)]
        if jm.nq == 2:  # continuous joint: (cos, sin)
            qp[jm.idx_q : jm.idx_q + 2] = np.cos(q[k]), np.sin(q[k])
        else:
            qp[jm.idx_q] = q[k]
    perm = [model.joints[model.getJointId(n)].idx_v for n in robot.joint_names]
    M = pin.crba(model, data, qp)
    M = np.triu(M) + np.triu(M, 1).T
    fid = model.getFrameId(robot.tip_name)
    J = pin.computeFrameJacobian(model, data, qp, fid, pin.LOCAL_WORLD_ALIGNED)[:3]
    return M[np.ix_(perm, perm)], J[:, perm]


def _literal_abc(M, J, passive, kp, kv):
    """A (eq. 8), B (eq. 9), C (eq. 10) with state x = (qd, q - q_d)."""
    N = M.shape[0]
    active = [i for i in range(N) if i not in passive]
    D = np.zeros((N, N))
    K = np.zeros((N, N))
    D[passive, passive] = kv
    K[passive, passive] = kp
    Minv = np.linalg.inv(M)
    A = np.block([[-Minv @ D, -Minv @ K], [np.eye(N), np.zeros((N, N))]])
    sel = np.zeros((N, len(active)))
    sel[active, np.arange(len(active))] = 1.0
    B = np.vstack([Minv @ sel @ J[:, active].T, np.zeros((N, 3))])
    C = np.hstack([np.zeros((3, N)), J])
    return A, B, C


def _literal_modes(M, J, passive, kp, kv):
    """(omega (m,), zeta (m,), R (m, 3, 3), R0 (3, 3)) by eqs. 12-17 with scipy.linalg.eig."""
    import scipy.linalg as sla

    m = len(passive)
    A, B, C = _literal_abc(M, J, passive, kp, kv)
    lam, VL, VR = sla.eig(A, left=True, right=True)
    # 2n poles at 0 (rigid mode, Jordan blocks) and m conjugate pairs; keep Im > 0 of the pairs
    vib = [k for k in np.argsort(-np.abs(lam))[: 2 * m] if lam[k].imag > 0]
    assert len(vib) == m
    out = []
    for k in vib:
        u = VR[:, k]
        v_star = VL[:, k].conj() / (VL[:, k].conj() @ u)  # row of U^-1 (eq. 13)
        R = -2.0 * np.real(np.conj(lam[k]) * np.outer(C @ u, v_star @ B))  # eq. 17
        out.append((abs(lam[k]), -lam[k].real / abs(lam[k]), R))
    out.sort(key=lambda t: t[0])
    active = [i for i in range(M.shape[0]) if i not in passive]
    J_v = J[:, active]
    R0 = J_v @ np.linalg.solve(M[np.ix_(active, active)], J_v.T)  # eq. 16
    return (
        np.array([o[0] for o in out]),
        np.array([o[1] for o in out]),
        np.array([o[2] for o in out]),
        R0,
    )


def _robot_abc(robot, q):
    M, J = _pin_M_J(robot, np.asarray(q))
    return _literal_abc(
        M, J, list(robot.passive_index), np.asarray(robot.stiffness), np.asarray(robot.damping)
    )


def _robot_modes(robot, q):
    M, J = _pin_M_J(robot, np.asarray(q))
    return _literal_modes(
        M, J, list(robot.passive_index), np.asarray(robot.stiffness), np.asarray(robot.damping)
    )


@pytest.fixture(scope="session")
def oracle():
    """Pinocchio + NumPy/SciPy reference: pin_M_J, literal_abc, literal_modes, robot_abc,
    robot_modes (see the functions above)."""
    pytest.importorskip("pinocchio")
    return SimpleNamespace(
        pin_M_J=_pin_M_J,
        literal_abc=_literal_abc,
        literal_modes=_literal_modes,
        robot_abc=_robot_abc,
        robot_modes=_robot_modes,
    )


def perturbed(robot, leaf: str, index: tuple, delta: float):
    """The robot with ``leaf[index] += delta`` (finite differences of design parameters)."""
    return robot.replace(**{leaf: getattr(robot, leaf).at[index].add(delta)})


# -- map jobs: injected hooks (racjax.maps.runner.Hooks) --------------------------------------
def stop_hooks(n: int, mode: str = "interrupt"):
    """Hooks that stop a map job before the (n + 1)-th tile it computes in this run: raise
    KeyboardInterrupt (``mode="interrupt"``, as Ctrl-C) or ``os._exit(137)`` (``"exit"``, as
    kill -9 between tiles)."""
    from racjax.maps.runner import Hooks

    def tile(count, k):
        if count == n:
            if mode == "exit":
                os._exit(137)
            raise KeyboardInterrupt

    return Hooks(tile=tile)


def cli_hooks(monkeypatch, hooks) -> None:
    """Make ``racjax map`` (racjax.cli.map) run its job with ``hooks``."""
    import functools

    import racjax.cli.map
    from racjax.maps.runner import map_workspace

    monkeypatch.setattr(
        racjax.cli.map, "map_workspace", functools.partial(map_workspace, hooks=hooks)
    )
