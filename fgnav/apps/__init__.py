"""Applications: commands built on the library layers (each a typed ``run_*`` function that
``fgnav.cli`` calls with explicit arguments)."""
