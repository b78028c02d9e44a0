"""Regenerate docs/configuration.md from the typed config: .venv/bin/python scripts/gen_config_doc.py > docs/configuration.md"""
from fusion.config import Config
def walk(model, prefix, out):
    for name, f in model.model_fields.items():
        ann = f.annotation
        if hasattr(ann, "model_fields"):
            walk(ann, prefix + name + ".", out)
        else:
            d = f.default.value if hasattr(f.default, "value") else f.default
            out.append(f"| `{prefix}{name}` | `{d}` | {f.description or ''} |")
rows = []
walk(Config, "", rows)
print("# Configuration\n\nYAML, one section per subsystem; unknown keys are errors naming the dotted key; every field")
print("below has the default shown. `fusion config` prints the resolved config. Generated from `fusion/config.py`")
print("by `scripts/gen_config_doc.py`.\n\n| key | default | meaning [unit] |\n|---|---|---|")
print("\n".join(rows))
