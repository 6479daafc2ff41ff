"""Member folders and checkpoints from before models/ held one package per family (issue 24)
fail with one line that names the retrain command; they are not loaded."""

from __future__ import annotations

import lightning
import pytest
import torch
import yaml

from common.errors import MissingMemberError, ModelError
from data.cache.format import sha256_file
from ensemble.checkpoints import read_member
from ensemble.members import MemberSpec
from models.lapred.member import LaPredMember

OLD_CLASSES = [
    ("lapred", "xy", "models.lapred.LaPredMember"),
    ("pgp", "path", "models.pgp_path.PGPPathMember"),
    ("cv", "cv", "models.baselines.ConstantVelocity"),
]


def old_member(folder, model: str, decoder: str, target: str) -> None:
    """A member folder as train.py wrote it before: member.yaml naming ``target``."""
    best = folder / "checkpoints" / "best.ckpt"
    best.parent.mkdir(parents=True)
    torch.save({"state_dict": {}, "hyper_parameters": {"decoder": decoder}}, best)
    record = {
        "member": {"model": model, "decoder": decoder, "class": target},
        "config": {"model": {"module": {"_target_": f"models.{model}.build"}}},
        "data_hash": "abc",
        "checkpoint_sha256": sha256_file(best),
    }
    record["member"].update(variant="deterministic", seed=0)
    record["config"]["variant"] = {"passes": 1}
    (folder / "member.yaml").write_text(yaml.safe_dump(record))


@pytest.mark.parametrize(("model", "decoder", "target"), OLD_CLASSES)
def test_an_old_member_folder_names_its_retrain_command(tmp_path, model, decoder, target):
    old_member(tmp_path, model, decoder, target)
    with pytest.raises(MissingMemberError) as caught:
        read_member(tmp_path, MemberSpec(model, "deterministic", 0))
    message = str(caught.value)
    assert "\n" not in message and target in message
    command = f"python train.py model={model} variant=deterministic seed=0"
    assert command in message and "force=true" in message
    assert ("model.decoder=path" in message) == (decoder == "path")


def test_an_old_checkpoint_is_refused_in_one_line(tmp_path):
    """Loading (or resuming from) a checkpoint without this layout's mark."""
    model = LaPredMember(hidden=8)
    path = tmp_path / "old.ckpt"
    checkpoint = {
        "state_dict": model.state_dict(),
        "hyper_parameters": dict(model.hparams),
        "pytorch-lightning_version": lightning.__version__,
    }
    torch.save(checkpoint, path)
    with pytest.raises(ModelError) as caught:
        LaPredMember.load_from_checkpoint(path, weights_only=True)
    message = str(caught.value)
    assert "\n" not in message and "force=true" in message
