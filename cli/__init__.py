"""The ``placerec`` command line (Typer). It parses, validates and calls the library."""
