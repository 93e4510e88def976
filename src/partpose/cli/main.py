"""``partpose <verb>``: one CLI; each verb module defines ``Config``, ``main(config)`` and ``HELP``.

Verb modules register in ``VERBS`` (name -> module path) and are imported only when used, so that
``partpose --help`` stays fast and a verb's heavy dependencies (torch, open3d) load only for that verb.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from partpose.cli.config import add_dataclass_arguments, config_from_namespace
from partpose.errors import PartposeError

VERBS: dict[str, str] = {
    "info": "partpose.cli.info",
}

OPTIONAL_VERBS: dict[str, str] = {
    "eval": "partpose.cli.eval",
    # verbs added by later work; listed here only when their module exists
    "synth": "partpose.cli.synth",
    "train": "partpose.cli.train",
    "predict": "partpose.cli.predict",
    "refine": "partpose.cli.refine",
    "calibrate": "partpose.cli.calibrate",
    "grasp": "partpose.cli.grasp",
    "serve": "partpose.cli.serve",
    "detect": "partpose.cli.detect",
    "annotate": "partpose.cli.annotate",
    "realism": "partpose.cli.realism",
    "ros2": "partpose.cli.ros2",
}


def _available_verbs() -> dict[str, str]:
    verbs = dict(VERBS)
    for name, mod in OPTIONAL_VERBS.items():
        if importlib.util.find_spec(mod) is not None:
            verbs[name] = mod
    return verbs


def build_parser(verbs: dict[str, str], only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="partpose", description="CAD model + image -> 6D part pose and grasp.")
    sub = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    for name, modname in verbs.items():
        if only is not None and name != only:
            sub.add_parser(name, help="")
            continue
        mod = importlib.import_module(modname)
        if hasattr(mod, "add_subcommands"):  # verbs with sub-verbs, e.g. `calibrate handeye`
            p = sub.add_parser(name, help=getattr(mod, "HELP", ""))
            mod.add_subcommands(p)
        else:
            extra = ({"epilog": mod.EPILOG, "formatter_class": argparse.RawDescriptionHelpFormatter}
                     if hasattr(mod, "EPILOG") else {})  # e.g. predict's table of methods, as printed
            p = sub.add_parser(name, help=getattr(mod, "HELP", ""), description=getattr(mod, "HELP", ""), **extra)
            add_dataclass_arguments(p, mod.Config)
            p.set_defaults(_module=mod)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    ros_args = None  # `partpose ros2 ... --ros-args -r a:=b -p x:=1`: the tail goes to rclpy untouched
    if "--ros-args" in argv:
        k = argv.index("--ros-args")
        argv, ros_args = argv[:k], argv[k:]
    verbs = _available_verbs()
    only = argv[0] if argv and argv[0] in verbs else None
    parser = build_parser(verbs, only=only)
    ns = parser.parse_args(argv)
    try:
        if hasattr(ns, "_run"):
            return int(ns._run(ns) or 0)
        mod = ns._module
        config = config_from_namespace(mod.Config, ns)
        if ros_args is not None:
            if "ros_args" not in getattr(mod.Config, "__dataclass_fields__", {}):
                raise PartposeError(f"--ros-args: only partpose ros2 takes ROS arguments, not {ns.verb}")
            import dataclasses

            config = dataclasses.replace(config, ros_args=tuple(ros_args))
        return int(mod.main(config) or 0)
    except PartposeError as e:
        print(f"partpose {ns.verb}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; finished outputs are kept and a rerun resumes", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
