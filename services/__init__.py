"""Thin process adapters (CLI, zenoh, rerun) over skelcomp_core and protocol."""
