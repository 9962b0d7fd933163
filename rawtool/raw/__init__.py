"""Pure numerics on arrays (no files): CFA and demosaicing, colour, tonemapping, noise."""
