"""SWEET pipeline library: simulation, data, keyframes (no Dagster imports)."""
