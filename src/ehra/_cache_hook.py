"""Enable JAX's persistent compilation cache for CLI runs (see ehra._cache)."""


def enable_cache() -> None:
    try:
        from ._cache import enable_compilation_cache
    except ImportError:  # pragma: no cover - module not present
        return
    enable_compilation_cache()
