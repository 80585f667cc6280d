"""The live and logged view: the Foxglove scene (scene) with Foxglove's jsonschemas (schema), the
live server (live) and the layout (layout)."""
