"""Run time: loop, clocks, deadline monitor, actuator limits, supervisor, reference, statistics,
real-time knobs and session wiring; imports ``maglev_rt.control``, ``maglev_rt.config`` and
``hal.base``/``hal.registry``.
"""
