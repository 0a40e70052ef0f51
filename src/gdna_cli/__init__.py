"""gdna-cli: generative detailed neural avatars (gDNA, CVPR 2022) on the free Anny body model."""

__version__ = "0.1.0"
