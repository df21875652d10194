"""Diagnoses: where a model and recorded data disagree, and which effect explains it.

``synth.diagnosis.diagnose``: ``basecal diagnose``, the sim-to-real diagnosis of a
recorded dataset folder (stages, candidates, verdict); ``synth.diagnosis.dotgrid``:
the camera stage on real photographs of a dot grid.
"""
