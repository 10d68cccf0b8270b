"""The study layer: protocol, storage, export and analysis (no viser, no app)."""
