"""Exports for other tools (``curate export``): curated object sets for other simulators
(``mjcf``), the camera student for a robot (``onnx``)."""
