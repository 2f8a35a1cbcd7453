"""The offline tools (simulator, analyser, calibration, replay, diagnostics viewer, benchmarks, demo).

Installed as ``rt.tools`` (the repository keeps them in ``tools/``): they need the ``offline``
extra (``pip install 'rt[offline]'``) and nothing on the controller's own path imports them.
"""
