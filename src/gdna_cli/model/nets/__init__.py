"""Neural fields: implicit MLPs with encodings, the 3D style-based feature generator, the discriminator."""
