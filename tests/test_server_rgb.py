"""The rgb path without processes: the image message, its decoding limits, the backbone turning
frames and discrete actions into the trunk's window (checked against PyTorch), and the policy
head's discrete action, on a real exported tiny rgb bundle."""

import io
from dataclasses import replace

import msgpack
import numpy as np
import pytest
import torch
from PIL import Image as PILImage
from rgb_fixtures import SIZE, frame, rgb_bundle, rgb_model_bundle  # noqa: F401 - pytest fixtures

from server import protocol as p
from server.backbone import BackboneConfig, BackboneCore
from server.heads import HeadCore


@pytest.fixture(scope="module")
def bundle(rgb_bundle):  # noqa: F811
    from export.bundle import load_bundle

    return load_bundle(rgb_bundle)


def image_payload(seq: int, pixels: np.ndarray, action: int | None, encoding: str = "png", **fields) -> bytes:
    image = p.image_message(seq, pixels, action, encoding)
    for name, value in fields.items():
        setattr(image, name, value)
    return p.encode_image(image)


def png_bytes(array: np.ndarray, mode: str) -> bytes:
    out = io.BytesIO()
    PILImage.fromarray(array, mode).save(out, format="PNG")
    return out.getvalue()


@pytest.mark.parametrize("encoding", p.IMAGE_ENCODINGS)
def test_image_round_trip(encoding):
    pixels = frame(np.random.default_rng(0))
    image = p.decode_image(image_payload(7, pixels, 2, encoding, reset_pose=(1.0, 2.0, 0.5)))
    assert (image.seq, image.action, image.encoding, image.width, image.height) == (7, 2, encoding, SIZE, SIZE)
    assert image.reset_pose == (1.0, 2.0, 0.5) and image.sent_ns > 0
    decoded = p.decode_pixels(image, SIZE, SIZE)
    assert decoded.dtype == np.uint8 and decoded.shape == (SIZE, SIZE, 3)
    error = np.abs(decoded.astype(int) - pixels).mean()
    assert error == 0 if encoding == "png" else error < 8  # PNG lossless, JPEG close


def test_first_frame_has_no_action():
    image = p.decode_image(image_payload(0, frame(np.random.default_rng(1)), None))
    assert image.action is None


def rejected(payload: bytes, height: int = SIZE, width: int = SIZE) -> p.ProtocolError:
    with pytest.raises(p.ProtocolError) as info:
        p.decode_pixels(p.decode_image(payload), height, width)
    return info.value


def test_bad_images_are_rejected_with_a_reason():
    rng = np.random.default_rng(2)
    good = frame(rng)
    # Unknown encoding.
    err = rejected(p.encode_image(p.Image(0, 1, "webp", SIZE, SIZE, b"RIFF....", None)))
    assert err.code == "bad_encoding" and "webp" in err.reason
    # Wrong size: declared, and encoded.
    err = rejected(image_payload(0, frame(rng, 16), None))
    assert err.code == "image_size" and "16x16" in err.reason and f"{SIZE}x{SIZE}" in err.reason
    err = rejected(image_payload(0, frame(rng, 16), None, width=SIZE, height=SIZE))
    assert err.code == "image_size" and "declared" in err.reason
    # Undecodable bytes, a truncated file, a JPEG labelled png.
    for data in (b"\x89PNG not really", png_bytes(good, "RGB")[:200], p.compress_pixels(good, "jpeg")):
        err = rejected(p.encode_image(p.Image(0, 1, "png", SIZE, SIZE, data, None)))
        assert err.code == "undecodable" and "png" in err.reason
    # Not RGB.
    gray = png_bytes(good[..., 0], "L")
    err = rejected(p.encode_image(p.Image(0, 1, "png", SIZE, SIZE, gray, None)))
    assert err.code == "undecodable" and "mode L" in err.reason
    # Schema: a bool action, a negative seq, a missing field.
    for fields in ({"action": True}, {"seq": -1}):
        image = p.image_message(0, good, 1, "png")
        message = {**msgpack.unpackb(p.encode_image(image)), **fields}
        err = rejected(msgpack.packb(message))
        assert err.code == "bad_field"
    assert rejected(msgpack.packb({"v": 1, "seq": 0, "stamp_ns": 1, "encoding": "png"})).code == "bad_field"


def test_decompression_bombs_never_expand():
    """A small PNG may declare a huge canvas: limits apply to the declared size, then the header."""
    bomb = png_bytes(np.zeros((3000, 3000, 3), np.uint8), "RGB")  # ~30 kB of zeros, 27 MB decoded
    assert len(bomb) < p.MAX_IMAGE_BYTES
    err = rejected(p.encode_image(p.Image(0, 1, "png", 3000, 3000, bomb, None)), 3000, 3000)
    assert err.code == "too_large"
    err = rejected(p.encode_image(p.Image(0, 1, "png", SIZE, SIZE, bomb, None)))
    assert err.code == "image_size" and "3000x3000" in err.reason
    err = rejected(p.encode_image(p.Image(0, 1, "png", SIZE, SIZE, b"\0" * (p.MAX_IMAGE_BYTES + 1), None)))
    assert err.code == "too_large"


@torch.no_grad()
def test_backbone_window_matches_pytorch_on_decoded_frames(bundle, rgb_model_bundle):  # noqa: F811
    """Frames and action indices in, embeddings out: equal to the PyTorch model on the same
    pixels and one-hot actions (the server's decode, one-hot and window layout are right)."""
    model = rgb_model_bundle[0]
    core = BackboneCore(bundle, BackboneConfig())
    rng = np.random.default_rng(3)
    K = core.K
    frames = [frame(rng) for _ in range(K + 2)]
    actions = [None, *rng.integers(0, 4, K + 1).tolist()]  # a_{t-1} with frame t
    for seq, (pixels, action) in enumerate(zip(frames, actions, strict=True)):
        core.add_image("cam", image_payload(seq, pixels, action), 0)
        (e,) = core.step(0)
    window = core.windows["cam"]
    expected_actions = np.eye(4, dtype=np.float32)[actions[3:]]  # steps 2..K+1 hold a_2..a_{K}, newest slot 0
    np.testing.assert_array_equal(window.actions[:-1], expected_actions[: K - 1])
    assert not window.actions[-1].any()
    observations = torch.from_numpy(np.stack(frames[-K:]).astype(np.float32))[None]
    one_hot = torch.from_numpy(window.actions.copy())[None]
    reference = model(observations, one_hot)[0].numpy()
    np.testing.assert_allclose(e.states, reference[2 * K - 4 :: 2], atol=1e-4)
    assert e.seqs == [K, K + 1] and e.states.shape == (2, core.D)


def test_a_bad_frame_leaves_the_robot_and_others_untouched(bundle):
    core = BackboneCore(bundle, BackboneConfig())
    rng = np.random.default_rng(4)
    core.add_image("good", image_payload(0, frame(rng), None), 0)
    core.add_image("also", image_payload(0, frame(rng), None), 0)
    with pytest.raises(p.ProtocolError, match="image_size"):
        core.add_image("also", image_payload(1, frame(rng, 16), 1), 0)
    with pytest.raises(p.ProtocolError, match="bad_field"):
        core.add_image("also", image_payload(1, frame(rng), 4), 0)  # 4 actions: indices 0..3
    assert {e.robot for e in core.step(0)} == {"good", "also"}
    core.add_image("also", image_payload(1, frame(rng), 3), 0)  # seq 1 was never admitted
    (e,) = core.step(0)
    assert e.robot == "also" and e.seqs == [0, 1]


def test_a_predict_window_of_frames_equals_the_stepwise_embeddings(bundle):
    core = BackboneCore(bundle, BackboneConfig())
    rng = np.random.default_rng(6)
    K = core.K
    frames = [p.image_message(t, frame(rng), None if t == 0 else int(rng.integers(0, 4)), "png") for t in range(K + 2)]
    for image in frames:
        core.add_image("r", p.encode_image(image), 0)
        (e,) = core.step(0)
    window = [replace(image, seq=t) for t, image in enumerate(frames[-K:])]
    whole = core.predict(p.encode_image_predict_request(p.ImagePredictRequest(window)))
    np.testing.assert_allclose(e.states, whole.states[-2:], atol=1e-4)
    np.testing.assert_allclose(e.actions, whole.actions[-1:], atol=1e-4)
    too_long = p.encode_image_predict_request(p.ImagePredictRequest(frames))
    with pytest.raises(p.ProtocolError, match=f"K={K}"):
        core.predict(too_long)
    scans = p.encode_predict_request(p.PredictRequest(np.ones((2, 720), np.float32), np.zeros((2, 1), np.float32)))
    with pytest.raises(p.ProtocolError, match="frames"):  # a LaserScan window is not what it serves
        core.predict(scans)


def test_an_rgb_bundle_with_continuous_actions_is_refused(bundle):
    class Continuous:
        config = bundle.config.replace(action="continuous")

    with pytest.raises(ValueError, match="discrete"):
        BackboneCore(Continuous(), BackboneConfig())


def test_policy_head_publishes_the_argmax_index_with_the_logits(bundle):
    core = BackboneCore(bundle, BackboneConfig())
    rng = np.random.default_rng(5)
    for seq in range(3):
        core.add_image("r", image_payload(seq, frame(rng), None if seq == 0 else 1), 0)
        embeddings = core.step(0)
    head = HeadCore("policy", bundle.heads["policy"], "replica", discrete=True)
    (out,) = head.run(embeddings, [0])
    assert out.action.shape == (4,) and out.index == int(np.argmax(out.action))
    decoded = p.decode_action(p.encode_action(out))
    assert decoded.index == out.index and np.array_equal(decoded.action, out.action)
    # A continuous bundle's action carries no index, as before.
    (plain,) = HeadCore("policy", bundle.heads["policy"], "replica").run(embeddings, [0])
    assert p.decode_action(p.encode_action(plain)).index is None
