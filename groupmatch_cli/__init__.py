"""The groupmatch command-line app (installed as ``groupmatch_cli``)."""
