"""Layer 12, the ``placerec`` command line (Typer): one module per command group. It parses the
options, validates what only the command line knows, calls the library and prints; it computes nothing
itself.

May import: every layer.
"""
