"""The viser browser app and the ``thrifty-study`` CLI (top layer: may import core and study)."""
