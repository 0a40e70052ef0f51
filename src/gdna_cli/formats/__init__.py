"""Every file format with its version: avatar files, meshes, glTF, BVH, pose files, model files, dataset params.

Axis conventions (Z up, facing -Y; the glTF and BVH maps) live in :mod:`gdna_cli.formats.conventions`.
"""
