"""Ensemble configs -> members on disk, and the errors for missing or mismatched members."""

from pathlib import Path

import pytest
from omegaconf import OmegaConf

from common.errors import EnsembleError, MemberMismatchError, MissingMemberError
from ensemble.members import MemberSpec, available_seeds, load_members, resolve_members
from tests.fixtures.ensemble import fabricate_targets, write_member

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "ensemble"


def test_every_ensemble_config_resolves():
    expected = {
        "4x_mixed": 12,
        "1x_mixed": 3,
        "3x_lapred": 3,
        "3x_laformer": 3,
        "3x_pgp": 3,
        "dropout_lapred": 1,
        "dropout_laformer": 1,
        "dropout_pgp": 1,
    }
    for name, count in expected.items():
        cfg = OmegaConf.to_container(OmegaConf.load(CONFIGS / f"{name}.yaml"))
        assert cfg["name"] == name
        specs = resolve_members(cfg)
        assert len(specs) == count, name
    mixed = resolve_members(OmegaConf.to_container(OmegaConf.load(CONFIGS / "4x_mixed.yaml")))
    assert {s.model for s in mixed} == {"lapred", "laformer", "pgp"}
    assert sorted({s.seed for s in mixed}) == [0, 1, 2, 3]
    dropout = resolve_members(OmegaConf.to_container(OmegaConf.load(CONFIGS / "dropout_pgp.yaml")))
    assert dropout == [MemberSpec("pgp", "dropout", 0)]


def test_empty_and_duplicate_ensembles_are_refused():
    with pytest.raises(EnsembleError, match="is empty"):
        resolve_members({"name": "nothing", "members": []})
    with pytest.raises(EnsembleError, match="twice"):
        resolve_members({"name": "d", "members": [{"model": "pgp", "seeds": [0, 0]}]})
    with pytest.raises(EnsembleError, match="lacks 'seeds'"):
        resolve_members({"name": "d", "members": [{"model": "pgp"}]})


@pytest.fixture
def root(tmp_path):
    targets = fabricate_targets(5, seed=2)
    for seed in (0, 1):
        write_member(tmp_path, targets, "pgp", "deterministic", seed, "val", "hashA")
    return tmp_path, targets


def test_missing_member_names_the_train_command(root):
    path, targets = root
    with pytest.raises(MissingMemberError) as info:
        load_members(
            path, [MemberSpec("pgp", "deterministic", 0), MemberSpec("lapred", "dropout", 2)], "val"
        )
    message = str(info.value)
    assert "members/lapred/dropout/seed=2" in message
    assert "python train.py model=lapred variant=dropout seed=2" in message


def test_missing_proposal_file_names_the_command(root):
    path, _ = root
    with pytest.raises(MissingMemberError, match="no train_val proposals.*train.py model=pgp"):
        load_members(path, [MemberSpec("pgp", "deterministic", 0)], "train_val")


def test_data_hash_mismatch_names_both_members(root):
    path, targets = root
    write_member(path, targets, "lapred", "deterministic", 0, "val", "hashB")
    specs = [MemberSpec("pgp", "deterministic", 1), MemberSpec("lapred", "deterministic", 0)]
    with pytest.raises(MemberMismatchError) as info:
        load_members(path, specs, "val")
    message = str(info.value)
    assert "pgp/deterministic/seed=1" in message and "lapred/deterministic/seed=0" in message
    assert "hashA" in message and "hashB" in message


def test_token_mismatch_between_members_names_both(root):
    path, _ = root
    other = fabricate_targets(5, seed=3, prefix="x")
    write_member(path, other, "laformer", "deterministic", 0, "val", "hashA")
    specs = [MemberSpec("pgp", "deterministic", 0), MemberSpec("laformer", "deterministic", 0)]
    with pytest.raises(MemberMismatchError) as info:
        load_members(path, specs, "val")
    assert "laformer/deterministic/seed=0" in str(info.value)
    assert "pgp/deterministic/seed=0" in str(info.value)


def test_loading_checks_against_the_split_tokens(root):
    path, targets = root
    loaded = load_members(path, [MemberSpec("pgp", "deterministic", 0)], "val", targets.tokens)
    assert loaded[0].proposals.tokens == targets.tokens
    with pytest.raises(MemberMismatchError, match="split's targets"):
        load_members(path, [MemberSpec("pgp", "deterministic", 0)], "val", targets.tokens[1:])
    assert available_seeds(path, "pgp", "deterministic", "val") == [0, 1]
