"""Learning (seed Sec. 4.3–4.4): the stage-1 model (``stage1``: encoder, VAE, FDM, IDM, phase head) and
the stage-2 policy (``stage2``), their training loops (``train_stage1``, ``train_stage2``, shared
``training``), the data they read (``data``, ``sampler``, ``normalizer``, ``latents``), and inference
(``model_io`` reads trained models back, ``policy`` runs one)."""
