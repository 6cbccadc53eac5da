"""Evaluation: pose-error metrics (``metrics``), instance-segmentation metrics
(``segmentation``), and the accuracy-vs-latency profiler over the Pipeline's own stages
(``profiling``, scored by ``scoring``, summarised by ``report`` / ``plots`` / ``study``)."""
