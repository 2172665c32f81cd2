"""Baseline forecasters for the accuracy benchmark (DESIGN §5), beside our token-diffusion model.

- ``diffusion_bc``: continuous Diffusion-BC, a DDPM over the future's per-step displacements in the
  agent frame, with optional reachability guidance; it samples with our sampler
  (``model.diffusion.sampler.reverse_sample``).
- ``autoregressive``: Transformer-discrete, a causal Transformer over the codec's tokens.
- ``set-generator`` checkpoints hold the best-of-K set generator (``model.set_generator``) over a bundle's codec;
  ``reachcast attach-set-generator`` adds one to our bundle, which is how it is served.
- All use our policy's history features and encoder (``model.diffusion.history``) and train with its
  loop (``model.training_loop.fit``). ``base``: the duck-typed forecaster interface of
  ``model.evaluate``; ``forecasters``, ``store``, ``train``, ``cli``.

Load any checkpoint, ours or a baseline, with ``model.loading.load_forecaster``. Nothing is imported
here, so that importing the package stays cheap.
"""
