"""Imports every model family so that their ``@register_model`` factories run. Add new families here."""
import importlib

FAMILIES = ("interpolate", "tulip", "flash", "lidarsr", "swinir")

for _name in FAMILIES:
    try:
        importlib.import_module(f"flashsr.models.{_name}")
    except ModuleNotFoundError as e:  # a family still being written must not break the others
        if e.name != f"flashsr.models.{_name}":
            raise
