"""The models, numpy only: world, motion, sensing, the simulator, the tour, scenario configs, metrics, declared
options.
"""
