"""The proposal store: round trip, checksum, and refusal of bad files."""

import json
import zipfile

import numpy as np
import pytest

from common.errors import MemberMismatchError, ProposalFileError
from ensemble.proposals import load_proposals, save_proposals
from tests.fixtures.ensemble import fabricate_targets, member_proposals


def _meta(**changes):
    meta = {
        "model": "pgp",
        "variant": "dropout",
        "seed": 3,
        "passes": 2,
        "data_hash": "abc123",
        "checkpoint_sha256": "f" * 64,
        "split": "val",
        "created": "2026-01-01T00:00:00+00:00",
    }
    meta.update(changes)
    return meta


@pytest.fixture
def member(tmp_path):
    targets = fabricate_targets(6, seed=1)
    traj, prob = member_proposals(targets, "pgp", seed=3, passes=2, modes=5)
    path = tmp_path / "members" / "pgp" / "dropout" / "seed=3" / "proposals" / "val.npz"
    return path, targets.tokens, traj, prob


def test_round_trip_keeps_every_array_and_field(member):
    path, tokens, traj, prob = member
    save_proposals(path, tokens, traj, prob, _meta())
    loaded = load_proposals(path, expected_tokens=tokens)
    assert loaded.tokens == tokens
    assert loaded.traj.dtype == np.float32 and loaded.traj.shape == (6, 2, 5, 12, 2)
    np.testing.assert_array_equal(loaded.traj, traj)
    np.testing.assert_array_equal(loaded.prob, prob)
    assert loaded.meta == _meta()
    assert loaded.passes == 2 and loaded.modes == 5
    # No temp files left behind, and nothing in the file needs unpickling.
    assert [p.name for p in path.parent.iterdir()] == ["val.npz"]
    with np.load(path, allow_pickle=False) as archive:
        assert all(archive[name].dtype != object for name in archive.files)


def test_flipped_byte_is_refused(member):
    path, tokens, traj, prob = member
    save_proposals(path, tokens, traj, prob, _meta())
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ProposalFileError, match="corrupted") as info:
        load_proposals(path)
    assert str(path) in str(info.value)


def test_truncated_file_is_refused(member):
    path, tokens, traj, prob = member
    save_proposals(path, tokens, traj, prob, _meta())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(ProposalFileError, match="corrupted or truncated"):
        load_proposals(path)


def test_rewritten_array_fails_the_checksum(member):
    """An edit the zip layer cannot see (valid archive, changed numbers) is still caught."""
    path, tokens, traj, prob = member
    save_proposals(path, tokens, traj, prob, _meta())
    with np.load(path, allow_pickle=False) as archive:
        entries = {name: archive[name] for name in archive.files}
    entries["traj"] = entries["traj"] + 0.5
    np.savez(path, **entries)
    with pytest.raises(ProposalFileError, match="checksum mismatch"):
        load_proposals(path)


def test_nan_is_refused_naming_member_and_token(member):
    path, tokens, traj, prob = member
    traj = traj.copy()
    traj[4, 1, 2, 7, 0] = np.nan
    with pytest.raises(ProposalFileError) as info:
        save_proposals(path, tokens, traj, prob, _meta())
    message = str(info.value)
    assert "seed=3" in message and tokens[4] in message and "NaN" in message
    assert not path.exists()


def test_nan_written_by_someone_else_is_refused_on_load(member):
    path, tokens, traj, prob = member
    save_proposals(path, tokens, traj, prob, _meta())
    # Re-write the file as a foreign writer would, with a consistent checksum.
    import ensemble.proposals as store

    bad = traj.copy()
    bad[2, 0, 0, 0, 1] = np.inf
    meta_json = json.dumps(_meta(), sort_keys=True)
    token_array = np.array(tokens)
    np.savez(
        path,
        tokens=token_array,
        traj=bad,
        prob=prob,
        meta=np.array(meta_json),
        checksum=np.array(store._digest(token_array, bad, prob, meta_json)),
    )
    with pytest.raises(ProposalFileError, match=tokens[2]):
        load_proposals(path)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda t, p: (t, -p), "negative probability"),
        (lambda t, p: (t, p * 0.5), "do not sum to 1"),
        (lambda t, p: (t[:, :, :4], p), "prob has shape"),
        (lambda t, p: (t[..., :1], p), "expected \\[A, P, N, T, 2\\]"),
    ],
)
def test_bad_values_and_shapes_are_refused(member, edit, match):
    path, tokens, traj, prob = member
    traj, prob = edit(traj, prob)
    with pytest.raises(ProposalFileError, match=match):
        save_proposals(path, tokens, traj, prob, _meta())


def test_missing_meta_field_is_refused(member):
    path, tokens, traj, prob = member
    meta = _meta()
    del meta["checkpoint_sha256"]
    with pytest.raises(ProposalFileError, match="checkpoint_sha256"):
        save_proposals(path, tokens, traj, prob, meta)


def test_passes_must_match_meta(member):
    path, tokens, traj, prob = member
    with pytest.raises(ProposalFileError, match="meta.passes"):
        save_proposals(path, tokens, traj, prob, _meta(passes=1))


def test_tokens_must_match_the_split_in_set_and_order(member):
    path, tokens, traj, prob = member
    save_proposals(path, tokens, traj, prob, _meta())
    with pytest.raises(MemberMismatchError, match="different order"):
        load_proposals(path, expected_tokens=tokens[::-1])
    with pytest.raises(MemberMismatchError, match="1 missing"):
        load_proposals(path, expected_tokens=tokens[:-1] + ["other_token"])


def test_not_a_proposal_file(tmp_path):
    path = tmp_path / "val.npz"
    np.savez(path, something=np.zeros(3))
    with pytest.raises(ProposalFileError, match="not a proposal file"):
        load_proposals(path)
    assert zipfile.is_zipfile(path)
