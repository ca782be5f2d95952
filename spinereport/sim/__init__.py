"""Simulated acquisitions with ground truth (anatomy, spine, CT, DRR, operator; for the
clinic world also torso, detector, rigs, and clinic, which puts them together).

The entry points are :func:`spinereport.sim.simulate.simulate_case` and
:func:`spinereport.sim.simulate.ensure_demo_cases`; the command line is
``spinereport simulate`` (:mod:`spinereport.sim.simulate`).
"""
