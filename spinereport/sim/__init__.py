"""Simulated acquisitions with ground truth (anatomy, spine, CT, DRR, operator).

The entry points are :func:`spinereport.sim.simulate.simulate_case` and
:func:`spinereport.sim.simulate.ensure_demo_cases`; the command line is
``spinereport simulate`` (:mod:`spinereport.sim.simulate`).
"""
