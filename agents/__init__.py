"""Learned followers, evaluation, reports and the ``auvform`` command line."""
