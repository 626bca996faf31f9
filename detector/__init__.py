"""detector layer (see DESIGN.md)."""
