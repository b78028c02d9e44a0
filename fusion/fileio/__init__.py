"""File primitives below every layer (no numerics, no readers): atomic writes and YAML mappings.

``calibration/``, ``fusion/config.py`` and the tools all use these, so they live below ``fusion.tools``.
"""
