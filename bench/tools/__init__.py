"""Measurement tools outside the run -> report path: the determinism check and ``compare``
(``determinism``), per-step and per-decision timing (``timing``), the EM agreement and timing checks
(``em_check``) and executor throughput (``throughput``). Each is run as a command or a module
(``python -m bench.tools.<name>``); nothing in the run or report stations imports them."""
