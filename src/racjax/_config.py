"""Process-wide JAX configuration that racjax applies once, when ``import racjax`` runs.

Three settings, each with an environment variable that turns it off (read at import; set it
before ``import racjax``). See docs/configuration.md.

* **float64** (``jax_enable_x64``): every public entry point computes in double precision unless
  given float32 inputs (``robot.astype(jnp.float32)``). ``RACJAX_X64=0`` leaves JAX's setting
  alone (float32 by default: measures near 0 m/N lose most of their digits).
* **XLA's Eigen thread pool off on CPU** (``--xla_cpu_multi_thread_eigen=false``): that pool can
  deadlock (a vmapped program waits forever at 0 % CPU; seen with jaxlib 0.10.2 on 2 cores).
  XLA reads the option from ``XLA_FLAGS`` once, when JAX starts its backends, so racjax adds it
  to ``XLA_FLAGS``, starts the backends and puts ``XLA_FLAGS`` back as it was: the option holds
  for this process and no subprocess inherits it. Skipped when ``XLA_FLAGS`` already names the
  option, when ``RACJAX_XLA_EIGEN_WORKAROUND=0``, or when JAX's backends were started before
  ``import racjax`` (then it cannot take effect; import racjax first or set ``XLA_FLAGS``).
* **Persistent compilation cache** (JAX's ``jax_compilation_cache_dir``): compiled programs are
  kept in ``$XDG_CACHE_HOME/racjax/jax`` (default ``~/.cache/racjax/jax``), so a second run of
  the same code loads them instead of compiling (seconds per kernel). ``RACJAX_JAX_CACHE=0``
  (or off / no / false / none) disables it, ``RACJAX_JAX_CACHE=DIR`` moves it; a cache directory
  JAX already has (``JAX_COMPILATION_CACHE_DIR``) is left as it is.

:data:`APPLIED` records what was done (a dict, for reports and tests). :func:`apply` runs when
this module is first imported (``racjax/__init__.py`` imports it before anything else).
"""

from __future__ import annotations

import os

#: environment variables read at import
X64_ENV = "RACJAX_X64"
EIGEN_ENV = "RACJAX_XLA_EIGEN_WORKAROUND"
CACHE_ENV = "RACJAX_JAX_CACHE"
EIGEN_FLAG = "--xla_cpu_multi_thread_eigen=false"
_OFF = ("0", "off", "no", "false", "none")

#: what :func:`apply` did: keys "x64" (bool), "eigen_workaround" (str: applied / why not),
#: "compilation_cache" (directory or None)
APPLIED: dict = {}


def _off(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in _OFF


def _backends_started() -> bool:
    from jax._src import xla_bridge

    probe = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(probe()) if probe is not None else bool(getattr(xla_bridge, "_backends", {}))


def apply_eigen_workaround() -> str:
    """Turn XLA's multi-threaded Eigen pool off for this process without changing the
    environment that subprocesses inherit; returns "applied" or the reason it was skipped."""
    flags = os.environ.get("XLA_FLAGS")
    if _off(EIGEN_ENV):
        return f"skipped: {EIGEN_ENV}=0"
    if flags is not None and "xla_cpu_multi_thread_eigen" in flags:
        return "skipped: XLA_FLAGS already sets xla_cpu_multi_thread_eigen"
    import jax

    if _backends_started():
        return "skipped: JAX's backends were started before import racjax"
    os.environ["XLA_FLAGS"] = f"{flags or ''} {EIGEN_FLAG}".strip()
    try:
        jax.devices()  # XLA parses XLA_FLAGS here, once per process
    finally:
        if flags is None:
            del os.environ["XLA_FLAGS"]
        else:
            os.environ["XLA_FLAGS"] = flags
    return "applied"


def enable_compilation_cache() -> str | None:
    """Turn on JAX's persistent compilation cache for this process; returns its directory.

    None when :data:`CACHE_ENV` disables it or the directory cannot be created. A directory
    JAX already has (``JAX_COMPILATION_CACHE_DIR`` or an earlier ``jax.config.update``) is
    kept. Programs of every compile time are cached (also the many small eager programs of
    model set-up: ~25 ms to compile, ~9 ms to load).
    """
    import jax

    setting = os.environ.get(CACHE_ENV, "").strip()
    if setting.lower() in _OFF:
        return None
    existing = jax.config.jax_compilation_cache_dir  # type: ignore[attr-defined]
    if existing:
        return existing
    if not setting:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        setting = os.path.join(base, "racjax", "jax")
    try:
        os.makedirs(setting, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", setting)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return setting


def apply() -> dict:
    """Apply the three settings (module docstring) once; later calls return :data:`APPLIED`."""
    if APPLIED:
        return APPLIED
    import jax

    x64 = not _off(X64_ENV)
    if x64:
        jax.config.update("jax_enable_x64", True)
    APPLIED["x64"] = bool(jax.config.jax_enable_x64)  # type: ignore[attr-defined]
    APPLIED["compilation_cache"] = enable_compilation_cache()
    APPLIED["eigen_workaround"] = apply_eigen_workaround()
    return APPLIED


apply()
