"""racjax._config: what ``import racjax`` sets, in fresh processes (the settings are per
process): x64, the XLA Eigen workaround without a trace in the environment of subprocesses,
the persistent compilation cache, and the three opt-outs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import racjax

SRC = str(Path(racjax.__file__).parents[1])
VARS = ("XLA_FLAGS", "RACJAX_X64", "RACJAX_JAX_CACHE", "RACJAX_XLA_EIGEN_WORKAROUND")


def _run(code: str, **env) -> dict:
    """Run ``code`` in a fresh interpreter (no XLA_FLAGS or RACJAX_* unless given); its last
    stdout line is JSON."""
    base = {
        k: v for k, v in os.environ.items() if k not in VARS and k != "JAX_COMPILATION_CACHE_DIR"
    }
    base["PYTHONPATH"] = SRC + os.pathsep + base.get("PYTHONPATH", "")
    base["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run(
        [sys.executable, "-c", code],
        check=False,
        env={**base, **env},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


DEFAULTS = """
import json, os, subprocess, sys
import racjax, jax
from racjax import _config
child = subprocess.run([sys.executable, "-c", "import os; print(os.environ.get('XLA_FLAGS'))"],
                       capture_output=True, text=True).stdout.strip()
print(json.dumps({"applied": _config.APPLIED, "x64": jax.config.jax_enable_x64,
                  "flags": os.environ.get("XLA_FLAGS"), "child": child,
                  "cache": jax.config.jax_compilation_cache_dir}))
"""


def test_defaults_x64_workaround_and_cache_without_touching_the_environment(tmp_path):
    got = _run(DEFAULTS, XDG_CACHE_HOME=str(tmp_path))
    assert got["x64"] is True and got["applied"]["x64"] is True
    assert got["applied"]["eigen_workaround"] == "applied"
    assert got["flags"] is None and got["child"] == "None"  # nothing leaks to subprocesses
    expected = str(tmp_path / "racjax" / "jax")
    assert got["cache"] == expected == got["applied"]["compilation_cache"]
    assert (tmp_path / "racjax" / "jax").is_dir()


def test_users_xla_flags_are_kept(tmp_path):
    got = _run(DEFAULTS, XLA_FLAGS="--xla_cpu_multi_thread_eigen=true", RACJAX_JAX_CACHE="0")
    assert got["flags"] == "--xla_cpu_multi_thread_eigen=true"
    assert got["applied"]["eigen_workaround"].startswith("skipped: XLA_FLAGS already")
    assert got["cache"] in (None, "") and got["applied"]["compilation_cache"] is None


MECHANISM = """
import json, os
import racjax, jax, jax.numpy as jnp
from racjax import _config
# the same set-start-restore route with an observable flag: XLA dumps what it compiles
_config.EIGEN_ENV = "RACJAX_TEST_UNSET"
_config.EIGEN_FLAG = "--xla_dump_to=" + os.environ["DUMP_DIR"]
result = _config.apply_eigen_workaround()
flags_after = os.environ.get("XLA_FLAGS")
jax.jit(lambda x: 2.0 * x + 1.0)(jnp.ones(3)).block_until_ready()
print(json.dumps({"result": result, "flags": flags_after, "x64": jax.config.jax_enable_x64,
                  "applied": _config.APPLIED, "dumped": len(os.listdir(os.environ["DUMP_DIR"]))
                  if os.path.isdir(os.environ["DUMP_DIR"]) else 0}))
"""


def test_opt_outs_and_the_flag_reaches_xla_although_the_environment_is_restored(tmp_path):
    dump = tmp_path / "dump"
    got = _run(
        MECHANISM,
        RACJAX_X64="0",
        RACJAX_JAX_CACHE="off",
        RACJAX_XLA_EIGEN_WORKAROUND="0",
        DUMP_DIR=str(dump),
    )
    assert got["x64"] is False and got["applied"]["x64"] is False
    assert got["applied"]["compilation_cache"] is None
    assert got["applied"]["eigen_workaround"].startswith("skipped: RACJAX_XLA_EIGEN_WORKAROUND")
    # racjax left the backends unstarted, so the route could still run, and XLA saw the flag
    assert got["result"] == "applied" and got["flags"] is None
    assert got["dumped"] > 0
