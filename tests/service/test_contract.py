"""`service.contract` on its own: the metadata parser and the I/O check, on the values the service refuses."""

from __future__ import annotations

import pytest

from service.contract import ContractError, TensorSpec, check_io, parse_metadata

METADATA = {
    "mrm.version": "1",
    "mrm.trained": "true",
    "mrm.checkpoint_sha256": "ab" * 32,
    "mrm.net_height": "128",
    "mrm.net_width": "256",
    "mrm.flip": "false",
    "mrm.train_baseline_m": "0.54",
    "mrm.train_focal_ratio": "0.58",
    "mrm.opset": "17",
}
IMAGE = TensorSpec("image", "tensor(uint8)", ("N", "H", "W", 3))
DISPARITY = TensorSpec("disparity", "tensor(float)", ("N", "H", "W"))


def test_parse_metadata_reads_every_key() -> None:
    info = parse_metadata(METADATA)
    assert info.model_id == "monoresmatch-1-abababababab" and info.warning is None
    assert (info.net_height, info.net_width, info.flip, info.opset) == (128, 256, False, 17)
    assert (info.train_baseline_m, info.train_focal_ratio) == (0.54, 0.58)
    untrained = parse_metadata({**METADATA, "mrm.trained": "False", "mrm.checkpoint_sha256": ""})
    assert untrained.model_id == "monoresmatch-1-untrained" and untrained.warning


@pytest.mark.parametrize(
    ("props", "message"),
    [
        ({"mrm.trained": "yes"}, "not 'true' or 'false'"),
        ({"mrm.net_height": "abc"}, "not an integer"),
        ({"mrm.train_baseline_m": "-0.5"}, "must be positive"),
        ({"mrm.train_focal_ratio": "nan"}, "must be positive"),
    ],
)
def test_bad_metadata_values(props: dict[str, str], message: str) -> None:
    with pytest.raises(ContractError, match=message):
        parse_metadata({**METADATA, **props})


def test_missing_metadata_names_every_key() -> None:
    props = {k: v for k, v in METADATA.items() if k not in ("mrm.trained", "mrm.opset")}
    with pytest.raises(ContractError, match=r"lacks mrm\.trained, mrm\.opset"):
        parse_metadata(props)


def test_check_io_accepts_the_contract() -> None:
    check_io([IMAGE], [DISPARITY, TensorSpec("extra", "tensor(float)", (1,))])
    check_io([TensorSpec("image", "tensor(uint8)", (None, None, None, 3))], [DISPARITY])


@pytest.mark.parametrize(
    ("inputs", "outputs", "message"),
    [
        ([IMAGE, IMAGE], [DISPARITY], r"inputs are \['image', 'image'\]"),
        ([IMAGE], [TensorSpec("depth", "tensor(float)", ("N", "H", "W"))], r"outputs are \['depth'\]"),
        ([TensorSpec("image", "tensor(float)", ("N", "H", "W", 3))], [DISPARITY], "expected uint8"),
        ([TensorSpec("image", "tensor(uint8)", ("N", 3, "H", "W"))], [DISPARITY], "expected uint8"),
        ([IMAGE], [TensorSpec("disparity", "tensor(float)", ("N", 1, "H", "W"))], "expected float32"),
        ([TensorSpec("image", "tensor(uint8)", ("N", 384, "W", 3))], [DISPARITY], "H fixed to 384"),
        ([IMAGE], [TensorSpec("disparity", "tensor(float)", (1, "H", "W"))], "N fixed to 1"),
    ],
)
def test_check_io_refuses(inputs: list[TensorSpec], outputs: list[TensorSpec], message: str) -> None:
    with pytest.raises(ContractError, match=message):
        check_io(inputs, outputs)
