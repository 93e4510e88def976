"""``partpose info MODELS_DIR``: list the parts in a models folder with their size, symmetry and unit check;
``--views`` also builds (or loads) each part's sparse viewpoint model for the refiner and verifier and reports the
build time (cached beside the models in ``.partpose/``, or in ``$PARTPOSE_CACHE``). ``partpose info --methods``:
the preset methods of ``predict --method``, what each needs and its dev-set status."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from partpose.cli.config import arg

HELP = ("Show the parts of a models folder: diameter, extents, symmetries; flags unit mistakes. --methods: the "
        "predict methods, what they need and their dev-set status.")


@dataclass(frozen=True)
class Config:
    models: Path | None = arg(None, help="folder of meshes (PLY/OBJ/STL), e.g. a BOP models/ folder",
                              positional=True)
    units: str = arg("mm", help="units of the mesh files", choices=["mm", "m"])
    views: bool = arg(False, help="build the viewpoint models the refiner and verifier use (once per part; cached)")
    methods: bool = arg(False, help="print the methods of `predict --method`: stages, needs, dev-set status")


def main(config: Config) -> int:
    from rich.console import Console
    from rich.table import Table

    from partpose.data.catalog import Catalog
    from partpose.errors import InputError

    if config.methods:
        from partpose.estimators.presets import methods_table

        print(methods_table())
        if config.models is None:
            return 0
    elif config.models is None:
        raise InputError("give a models folder (partpose info MODELS_DIR), or --methods")
    cat = Catalog.from_dir(config.models, units=config.units)
    table = Table(title=f"{config.models} ({len(cat)} parts, mm)")
    for col in ("obj_id", "file", "vertices", "faces", "diameter", "size x/y/z", "symmetric", "colours"):
        table.add_column(col)
    for oid in cat.obj_ids:
        m = cat[oid]
        i = m.info
        table.add_row(str(oid), m.path.name, str(len(m.vertices)), str(len(m.faces)), f"{m.diameter:.1f}",
                      f"{i['size_x']:.1f} / {i['size_y']:.1f} / {i['size_z']:.1f}", "yes" if m.symmetric else "no",
                      "vertex" if m.colors is not None else ("texture" if m.texture is not None else "none"))
    console = Console()
    console.print(table)
    if config.views:
        import time

        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        from partpose.render.viewpoints import ViewpointConfig, load_or_build, viewpoint_model_path

        vc = ViewpointConfig()
        with Progress(TextColumn("viewpoint models"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=console) as bar:
            task = bar.add_task("views", total=len(cat))
            for oid in cat.obj_ids:
                cached = any(p.exists() for p in viewpoint_model_path(cat[oid], vc))
                t0 = time.perf_counter()
                vm = load_or_build(cat[oid], vc)
                what = "cached" if cached else f"built in {vm.build_s:.1f} s"
                bar.console.print(f"obj {oid}: {vc.n_views} views, {what} ({time.perf_counter() - t0:.1f} s)")
                bar.advance(task)
    return 0
