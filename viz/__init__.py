"""neuroelbow's viewers: matplotlib figures and rerun recordings.

Installed as ``neuroelbow.viz`` (the folder ``viz/`` of the source tree, mapped by
pyproject.toml's [tool.setuptools.package-dir]; no top-level ``viz`` is installed).
Depends on the core (``neuroelbow``); the core never imports this package, except
the command line, which imports its modules where a command draws or records.
Importing any of its modules changes no library's settings: no matplotlib backend
is chosen (figures are matplotlib.figure.Figure objects) and rerun is imported,
with its log filter, only where a recording is written or read.
"""
