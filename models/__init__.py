"""Ensemble members: LightningModules mapping a ``data.batch.SceneBatch`` to N proposals.

- ``models.base``: ``MemberModule`` (shared step, logging, optimiser, MC-dropout
  ``predict_proposals``) and ``MemberOutput``.
- ``models.lapred.LaPredMember``, ``models.pgp.PGPMember``,
  ``models.laformer.LAformerMember``: the three families.
- ``models.baselines.ConstantVelocity``: the devkit's constant-velocity-and-heading floor.
- ``models.layers``: shared encoders, attention, batched k-means.
"""
