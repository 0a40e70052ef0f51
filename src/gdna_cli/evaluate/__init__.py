"""Evaluation metrics in one place: Chamfer distances, posed IoU, skinning error, generation and fitting metrics."""
