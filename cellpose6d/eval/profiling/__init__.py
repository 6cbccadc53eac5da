"""Paired accuracy-vs-latency profiling through the product pipeline's own stages.

``spec`` (what to profile: ``ProfileConfig``), ``stages`` (the pipeline and the profiled
stages, built once per process), ``frame`` (one frame: stages, assignment to ground truth),
``cache`` (resumable records), ``engines`` (serial with metric workers, or Ray), ``run``
(``run_profile``). Errors are ``cellpose6d.eval.scoring``'s; reports ``cellpose6d.eval.report``'s.
"""
