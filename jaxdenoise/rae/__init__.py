"""Recurrent denoising autoencoder (Chaitanya et al. 2017)."""
