"""The DBC (rt.dbc), installed as package data (``rt.resources.dbc_path``)."""
