"""Reachability: the extended Dubins car, offline backward reachable sets, and guidance.

- ``dynamics``: ``DubinsLimits``, numpy step/rollout, ``states_from_positions`` and its ``states_vjp`` (torch).
- ``solver``: ``build_cache`` / ``save_cache`` / ``load_cache`` (numpy + scipy, offline).
- ``field``: ``ReachField``, the cached grids in memory with a differentiable 4-D lookup (and
  ``value_and_grad``, its derivatives by hand).
- ``guidance``: ``feasibility_hard``, ``soft_log_feasibility``, ``select_sets``, ``make_guidance`` (autograd),
  ``SoftFeasibilityGradient`` (the same gradient by hand).
- ``feasibility_kernel``: the hard check's values, compiled (numba), behind ``feasibility_hard`` on the CPU.
- ``runtime``: the Forecaster's glue: padded histories, final feasibility, the guidance hook.

Nothing is imported here, so that importing the package stays cheap.
"""
