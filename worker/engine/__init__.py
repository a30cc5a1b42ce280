"""The numerics: problem model, sets, disturbances, estimators, optimizers, DP. No web or process code.

The front door is :func:`worker.engine.solve.solve` (re-exported as ``worker.solve``).
"""
