"""Training infrastructure shared by stage 1 and stage 2: windows over datasets, normalisers."""
