"""fusion layer (see DESIGN.md)."""
