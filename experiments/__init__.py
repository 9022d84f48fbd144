"""Experiments: scripts that answer one question about the paper with figures files and tests.

Not part of the installed package (nothing in ``policy_store``, ``service`` or ``trainer`` imports
them); each runs from the repository root as ``python -m experiments.<name>`` and writes its
figures under ``docs/figures/``. The dated reports in ``docs/reports/`` read those files.
"""
