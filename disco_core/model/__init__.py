"""The model bundle ``NAME.disco/`` (DESIGN.md, "Formats")."""
