"""dynamem.memvla — a small multi-task torch policy that reads its DynaMem bank (the ``memvla`` backbone).

- ``model``       the network (image + proprio + prompt trunk; memory encoder and zero-gated masked
                  cross-attention readout; chunked-regression action head; progress and past-action heads)
- ``checkpoint``  safetensors checkpoints with the network config in the metadata; a strict loader
- ``train``       ``dynamem train``: demos + offline memory cache -> checkpoint, loss log and curve
- ``cli``         the ``train`` verb

Serving: ``dynamem serve memvla --arg checkpoint=PATH --memory dynamem`` (``server/adapters/memvla.py``).
docs/memvla.md is the model card. Importing this package imports nothing heavy; ``model`` needs torch.
"""
