"""neuroelbow's viewers: matplotlib figures and rerun recordings.

Depends on the core (``neuroelbow``); the core never imports this package.
"""
