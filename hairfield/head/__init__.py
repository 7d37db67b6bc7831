"""The head: its surface mesh, signed distance field (cached), and the scalp roots on it.

`model` reads, checks and caches the head (`HeadModel`, `load`, `from_scene`); `scalp`
places fiber roots on the scalp (blue-noise sampling, regions, combing). The scalp's
repulsion on the hair (paper eq. 8) is a load: `hairfield.loads.barrier`.
"""
