"""The on-board runtime: the engine's feature blocks -> detector -> alerts, with the vehicle bus.

Modules: ``engine`` (the Rust real-time chain's Python face), ``config`` (the edge TOML),
``runtime`` (``railfbg run``), ``pipeline`` (feature blocks -> detections -> alerts),
``recording`` (``railfbg record``). The bench (simulated interrogator, trips, demo) is
``railfbg.testbed``.
"""
