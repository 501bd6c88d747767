"""The controller's command line (``run``, ``rci``, ``select``), its exit statuses, the summary,
table and figures it writes, and the live view it serves."""
