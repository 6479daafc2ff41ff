"""The PGP member (Deo et al., CoRL 2021): graph traversals and a latent-variable decoder.

Contract: ``PGPMember(batch)`` composes encoder -> aggregator (policy, sampled traversals,
their contexts) -> decoder (samples, which its modes part turns into K modes), the parts
that ``decoder`` chooses: ``xy`` (PGP's own LVM of xy; models/pgp/decoder_xy.py) or
``path`` (the lane-path ablation; models/pgp/decoder_path.py, with its own attention,
route cues and latent, and teacher forcing along the ground-truth traversal).
``aggregator`` chooses how samples become modes at inference (kmeans: PGP's own; mbrm:
the MBRM solver, decoder=xy only). Settings groups: ``encoder``, ``traversal`` (sampling
budgets and the eval seed), ``head`` (the decoder's), ``modes`` and ``loss``. At eval,
sampling is seeded (``traversal.eval_seed``), so deterministic members repeat exactly and
MC-dropout passes differ only by dropout.
"""

from __future__ import annotations

import torch

from common.errors import ModelError
from data.batch import SceneBatch
from models.member import Design, FamilyMember
from models.pgp.aggregator import (
    Draws,
    PathTraversalAggregator,
    TraversalAggregator,
    TraversalSettings,
)
from models.pgp.decoder_path import PathDecoder, PathDecoderSettings, PGPPathOutput
from models.pgp.decoder_xy import LVMDecoder, PGPOutput, XYDecoderSettings
from models.pgp.encoder import EncoderSettings, GraphEncoder
from models.pgp.losses import PGPLoss, PGPPathLoss
from models.pgp.modes import (
    KMeansModes,
    KMeansSettings,
    MBRMModes,
    PathModes,
    PathModesSettings,
)


def groups(head: type, modes: type, loss: type) -> dict[str, type]:
    return {
        "encoder": EncoderSettings,
        "traversal": TraversalSettings,
        "head": head,
        "modes": modes,
        "loss": loss,
    }


XY = groups(XYDecoderSettings, KMeansSettings, PGPLoss)
PATH = groups(PathDecoderSettings, PathModesSettings, PGPPathLoss)
DESIGNS = {
    "xy": Design(GraphEncoder, TraversalAggregator, LVMDecoder, XY),
    "path": Design(GraphEncoder, PathTraversalAggregator, PathDecoder, PATH),
}
AGGREGATORS = ("kmeans", "mbrm")  # samples -> K modes at inference
MODES = {"xy": {"kmeans": KMeansModes, "mbrm": MBRMModes}, "path": {"kmeans": PathModes}}


class PGPMember(FamilyMember):
    """Graph encoder, traversal aggregator and decoder as DESIGNS[decoder] lists them; the
    decoder's modes part as MODES[decoder][aggregator] does."""

    FAMILY, DESIGNS = "pgp", DESIGNS

    def __init__(self, aggregator: str = "kmeans", lr: float = 6e-3, **options):
        decoder = options.get("decoder", "xy")
        if aggregator not in AGGREGATORS:
            raise ModelError(
                f"model.aggregator={aggregator!r} is not a PGP aggregator: use one of "
                f"{', '.join(AGGREGATORS)} (kmeans: PGP's own clustering, mbrm: the MBRM "
                "solver on the decoded samples)"
            )
        if decoder in MODES and aggregator not in MODES[decoder]:
            raise ModelError(
                f"model.aggregator={aggregator!r} needs PGP's own decoder (model.decoder=xy); "
                f"the decoder={decoder} ablation picks its proposals itself: use "
                f"{', '.join(MODES[decoder])}"
            )
        super().__init__(lr=lr, own={"aggregator": aggregator}, **options)

    def compose(self, design, settings) -> None:
        h, budgets = self.hparams, settings["traversal"]
        if min(budgets.samples_train, budgets.samples_val, budgets.samples_eval) < h.num_modes:
            raise ModelError(
                f"PGPMember: model.module.{h.decoder}.traversal.samples_train/_val/_eval must "
                f"be >= num_modes ({h.num_modes}) to cluster the samples into num_modes modes"
            )
        self.budgets = budgets
        self.encoder = design.encoder(h.hidden, h.dropout, settings["encoder"])
        self.aggregator = design.aggregator(h.hidden, h.dropout, budgets)
        modes = MODES[h.decoder][h.aggregator](h.num_modes, settings["modes"], budgets.eval_seed)
        # PGP's decoder reads the aggregator's context, as wide as its attention.
        wide = {"context": self.aggregator.attention.width} if h.decoder == "xy" else {}
        self.decoder = design.decoder(
            h.num_modes, h.hidden, h.dropout, settings["head"], modes, **wide
        )

    def draws(self, batch: SceneBatch) -> Draws:
        """Samples per target: fewer while fitting (validation only picks the best
        checkpoint); seeded at eval, so repeated passes differ only by dropout."""
        h = self.budgets
        if self.training:
            return Draws(h.samples_train, None)
        generator = torch.Generator(device=batch.hist.device).manual_seed(h.eval_seed)
        return Draws(h.samples_val if self.validating else h.samples_eval, generator)

    def forward(self, batch: SceneBatch) -> PGPOutput | PGPPathOutput:
        draws = self.draws(batch)
        graph = self.encoder(batch)
        traversals = self.aggregator(batch, graph, draws)
        out = self.decoder(batch, graph, traversals, draws)
        if self.training and self.criterion.teacher_forced:
            # The path ablation's teacher forcing, after the samples' own random draws.
            truth = self.aggregator.ground_truth(batch, graph)
            if truth is not None:
                out.teacher_traj, out.teacher_prior = self.decoder.along_ground_truth(
                    batch, graph, truth
                )
        return out


build = PGPMember.build
