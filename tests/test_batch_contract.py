"""The batch contract of multi-source training has one owner (issue 22, item 1):
``lerobot_layerroute.batch_contract``; the dataset side and the policy side import it."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

from lerobot_layerroute import batch_contract as contract
from lerobot_layerroute.policies import normalization

PACKAGE = Path(__file__).resolve().parents[1] / "lerobot_layerroute"
#: The contract's key names, as string literals.
KEY_LITERALS = re.compile(r"""["'](source_index|action_dim_mask|source_normalized|_is_pad)["']""")


def test_the_keys_are_written_in_the_contract_only():
    """Neither the mixture (training/data) nor the policies spell a contract key themselves."""
    offenders = []
    for folder in ("training/data", "policies"):
        for path in sorted((PACKAGE / folder).rglob("*.py")):
            for number, line in enumerate(path.read_text().splitlines(), 1):
                if KEY_LITERALS.search(line):
                    offenders.append(f"{path.relative_to(PACKAGE)}:{number}: {line.strip()}")
    assert not offenders, "\n".join(offenders)
    assert normalization.SOURCE_INDEX is contract.SOURCE_INDEX
    assert normalization.ACTION_DIM_MASK is contract.ACTION_DIM_MASK


def test_the_policy_normaliser_states_that_it_normalises_per_source():
    step = normalization.MultiSourceNormalizerStep(
        features={}, norm_map={}, sources=["a", "b"], source_features={"a": {}, "b": {}}
    )
    assert contract.per_source_normalizers([object(), step]) == [step]
    assert step.source_names == ["a", "b"]


def test_marked_batches_are_normalised_already_and_mixed_ones_are_refused():
    item: dict = {}
    contract.mark_source_normalized(item)
    assert contract.is_source_normalized(item[contract.INFO])
    assert not contract.is_source_normalized({}) and not contract.is_source_normalized(None)
    collated = {contract.SOURCE_NORMALIZED: torch.tensor([True, True])}
    assert contract.is_source_normalized(collated)
    with pytest.raises(ValueError, match="mixes frames normalised by their source with raw ones"):
        contract.is_source_normalized({contract.SOURCE_NORMALIZED: torch.tensor([True, False])})


def test_masks_padding_and_passthrough():
    assert contract.action_dim_mask(3, 5).tolist() == [True, True, True, False, False]
    padded = contract.pad_last(torch.ones(2, 3), 5)
    assert padded.shape == (2, 5) and padded[:, 3:].eq(0).all() and padded[:, :3].eq(1).all()
    assert contract.pad_last(torch.ones(2, 5), 4).shape == (2, 5)
    assert contract.camera_pad_key("observation.images.wrist") == "observation.images.wrist_is_pad"
    assert contract.pad_base("observation.images.wrist_is_pad") == "observation.images.wrist"
    assert contract.pad_base("observation.state") is None
    batch = {contract.SOURCE_INDEX: torch.tensor([1, 0]), contract.ACTION_DIM_MASK: torch.ones(2, 4).bool()}
    out = contract.attach_passthrough({"action": torch.zeros(2)}, batch, torch.device("cpu"))
    assert set(out) == {"action", *contract.PASSTHROUGH_KEYS}
    assert out[contract.SOURCE_INDEX].tolist() == [1, 0]
    assert contract.meta_sources(type("Meta", (), {"source_names": ("g1", "g2")})()) == ["g1", "g2"]
    assert contract.meta_sources(object()) is None
