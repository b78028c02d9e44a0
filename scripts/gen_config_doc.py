"""Regenerate the parameter references from the typed models:

    .venv/bin/python scripts/gen_config_doc.py > docs/configuration.md
    .venv/bin/python scripts/gen_config_doc.py sim > docs/simulation-parameters.md
"""
import sys
import typing

from fusion.config import Config
from fusion.sim.config import ScenarioConfig


def walk(model, prefix, out):
    for name, f in model.model_fields.items():
        ann = f.annotation
        inner = [a for a in typing.get_args(ann) if hasattr(a, "model_fields")]
        if hasattr(ann, "model_fields"):
            walk(ann, prefix + name + ".", out)
            continue
        d = f.default.value if hasattr(f.default, "value") else f.default
        if f.is_required():
            d = "(required)"
        if f.default_factory is not None:
            d = f.default_factory()
            if isinstance(d, dict):
                d = {k: (v.model_dump() if hasattr(v, "model_dump") else v) for k, v in d.items()}
            elif isinstance(d, list):
                d = [v.model_dump() if hasattr(v, "model_dump") else v for v in d]
        out.append(f"| `{prefix}{name}` | `{d}` | {f.description or ''} |")
        for m in inner:
            if typing.get_origin(ann) in (list,) or "list" in str(ann):
                walk(m, prefix + name + "[].", out)


def table(model) -> str:
    rows = []
    walk(model, "", rows)
    return "| key | default | meaning [unit] |\n|---|---|---|\n" + "\n".join(rows)


if len(sys.argv) > 1 and sys.argv[1] == "sim":
    from fusion.sim import config as sc

    print("# Simulation parameters\n\nEvery key of a scenario file (`fusion simulate SCENARIO|FILE`), with its default. Generated from")
    print("`fusion/sim/config.py` by `scripts/gen_config_doc.py sim`. Units: SI unless the name says (`_deg`, `_c`).\n")
    print(table(ScenarioConfig))
    for kind in (sc.Accelerate, sc.Cruise, sc.Turn, sc.Stop, sc.Multipath, sc.Fault, sc.GnssQualityNoise):
        print(f"\n## `{kind.__name__}` — {(kind.__doc__ or '').strip().splitlines()[0] if kind.__doc__ else ''}\n")
        print(table(kind))
else:
    print("# Configuration\n\nYAML, one section per subsystem; unknown keys are errors naming the dotted key; every field")
    print("below has the default shown. `fusion config` prints the resolved config. Generated from `fusion/config.py`")
    print("by `scripts/gen_config_doc.py`.\n")
    print(table(Config))
