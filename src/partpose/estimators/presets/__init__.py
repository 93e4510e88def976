"""Named pipelines (``--method``): ``registry.py`` the one table (stages, needs, dev-set status), ``factories.py``
the pipelines, ``stages.py`` the lazy stage adapters."""

from partpose.estimators.presets.registry import (
    RETIRED,
    Preset,
    default_preset,
    get_preset,
    list_presets,
    make_pipeline,
    methods_table,
    register_preset,
    set_threads,
)

__all__ = ["RETIRED", "Preset", "default_preset", "get_preset", "list_presets", "make_pipeline", "methods_table",
           "register_preset", "set_threads"]
