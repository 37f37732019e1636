"""Query → pruned pose, evaluation, reports, and the presist CLI."""
