"""Rig files shipped with cagecap (resolved by name, e.g. ``--rig synthetic-8cam``)."""
