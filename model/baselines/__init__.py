"""The paper's baselines, beside our token-diffusion model.

- ``diffusion_bc``: continuous Diffusion-BC, a DDPM over the future's per-step displacements in the
  agent frame, with optional reachability guidance; it samples with our sampler
  (``model.diffusion.sampler.reverse_sample``).
- ``autoregressive``: Transformer-discrete, a causal Transformer over the codec's tokens.
- ``store``: their checkpoints (and the set generator's, ``model.set_generator_train``), a manifest with a
  ``kind`` that ``model.engines.registry`` loads by.

Both use our policy's history features and encoder (``model.diffusion.history``) and train with the shared
loop (``model.fitting``); they are served as engines (``model.engines.baselines``). Nothing is imported here,
so that importing the package stays cheap.
"""
