"""Control law: plant physics, MPC, QP backends and warm start, estimators; imports numpy and the
solvers only, nothing else of the project.
"""
