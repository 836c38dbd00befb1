"""The Dagster asset graph of the SWEET pipeline, one module per stage (see definitions.py)."""
