"""Plain helpers shared by the tests (no fixtures: those live in the conftest.py files).

``cli``: the CLI in a subprocess and its one-line errors; ``gen``: small generator runs and
their arrays; ``faults``: the fault suite's scenarios, runners and whole-file comparisons;
``models``: hand-written MJCF; ``predictors``: a stand-in predictor for the view tests;
``lerobot``: the real lerobot, with a stand-in for the torchvision import it cannot make here.
"""
