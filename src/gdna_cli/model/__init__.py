"""The method, pure torch and no I/O: canonical fields, forward skinning, grids, MISE, training targets, networks.

Nothing here imports the data pipeline, rendering, file formats, fitting, training or the CLI
(``tests/test_imports.py`` keeps it so).
"""
