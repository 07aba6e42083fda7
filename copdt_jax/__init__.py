"""CoPDT in JAX/Flax: datasets, networks, losses, training stages and the deployment step."""
