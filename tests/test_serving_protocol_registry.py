"""The protocol registry (issue 22): ``--protocol`` choices and lookups come from it, no names elsewhere."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from lerobot_layerroute.serving import protocols
from lerobot_layerroute.serving.protocols import (
    PROTOCOLS,
    FrameProtocol,
    make_protocol,
    protocol_factory,
    protocol_names,
    protocol_summary,
    register_protocol,
)
from lerobot_layerroute.serving.protocols.openpi import OpenPIProtocol
from lerobot_layerroute.serving.protocols.starvla import StarVLAProtocol
from lerobot_layerroute.serving.serve import _parse_args

SERVE = Path(protocols.__file__).resolve().parents[1] / "serve.py"


def test_cli_choices_are_the_registry():
    assert protocol_names() == ["openpi", "starvla", "vla-eval"] == list(PROTOCOLS)
    assert _parse_args(["--checkpoint=x"]).protocol == "openpi"
    for name in protocol_names():
        assert _parse_args(["--checkpoint=x", f"--protocol={name}"]).protocol == name
        assert protocol_summary(name)
    with pytest.raises(SystemExit):
        _parse_args(["--checkpoint=x", "--protocol=nope"])


def test_frame_protocols_map_to_their_classes():
    assert isinstance(PROTOCOLS["openpi"], FrameProtocol) and PROTOCOLS["openpi"].cls is OpenPIProtocol
    assert PROTOCOLS["starvla"].cls is StarVLAProtocol
    with pytest.raises(ValueError, match="not served frame by frame"):
        make_protocol("vla-eval", policy=None)
    with pytest.raises(
        ValueError, match="Unknown protocol 'nope'; expected one of openpi, starvla, vla-eval"
    ):
        protocol_factory("nope")


def test_a_name_is_registered_once(monkeypatch):
    monkeypatch.setattr(protocols, "PROTOCOLS", dict(PROTOCOLS))
    register_protocol("other", lambda policy, options: None)
    assert "other" in protocols.PROTOCOLS
    with pytest.raises(ValueError, match="registered already"):
        register_protocol("openpi", lambda policy, options: None)


def test_serve_has_no_protocol_name_branches():
    tree = ast.parse(SERVE.read_text())
    names = set(protocol_names())
    compared = [
        ast.unparse(node)
        for node in ast.walk(tree)
        if isinstance(node, ast.Compare)
        and any(isinstance(o, ast.Constant) and o.value in names for o in [node.left, *node.comparators])
    ]
    assert not compared, compared
