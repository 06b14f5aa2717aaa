"""Seeing the stack: a bag's episode as an animation (:mod:`viz.render`), a live run in Foxglove
(:mod:`viz.foxglove_server`), and the Foxglove layout shipped with the repository
(:mod:`viz.layout`)."""

FOXGLOVE_PORT = 8765
"""Foxglove's default WebSocket port (the live view's, unless ``--foxglove PORT`` says another)."""
