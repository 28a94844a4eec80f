"""API layer: the PettingZoo environments and the centralised Gymnasium view.

Each ``*_v0`` module follows PettingZoo's convention: ``parallel_env(**kwargs)`` (the real
implementation), ``env(**kwargs)`` (AEC, derived with ``parallel_to_aec``) and ``raw_env``.
"""
