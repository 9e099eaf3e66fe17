"""The tools wing: demo, bench, soak, replay, viz, calibrate, `mimir stats` and the benchmarks.

Tools may import every layer (the services, the world, training); nothing below them imports a tool.
"""
