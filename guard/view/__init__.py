"""The live and logged view: the Foxglove scene (scene), the live server (live) and the layout
(layout)."""
