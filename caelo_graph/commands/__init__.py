"""The command layer: one module per ``caelo-graph`` command (load -> call the library -> write).

``cli.py`` parses argv and dispatches here; the library never imports this package.
"""
