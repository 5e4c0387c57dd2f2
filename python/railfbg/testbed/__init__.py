"""The bench: trip files, the simulated interrogator, the demos and their commands.

Nothing that runs on the car (edge, ingest, dsp, detect, alerts, vehicle) imports this package.
"""
