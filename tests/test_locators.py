"""Object localisation back-ends of gstvla-annotate: instruction parsing, plane fit, box -> points, the
segmentation labels and an open-vocabulary detector (a tiny random OWLv2 saved to disk, loaded by path)."""

import numpy as np
import pytest
import torch

from lerobot_gstvla.data.annotation.locators import (
    DetectorLocator,
    SegmentationLocator,
    backproject_depth,
    box_centre_point,
    box_to_mask,
    fit_plane,
    parse_instruction,
)

K = np.array([[80.0, 0, 32], [0, 80.0, 32], [0, 0, 1]])


def scene():
    """A plane 0.8 m away (z-depth) with a 10 x 10 pixel box 8 cm nearer, rows 20-29, columns 30-39."""
    depth = np.full((64, 64), 0.8)
    depth[20:30, 30:40] = 0.72
    depth[:2] = 0.0  # invalid band
    return depth


@pytest.mark.parametrize(
    ("text", "want"),
    [
        ("pick up the red cube and move it to the purple target", ("red cube", "purple target")),
        ("pick up the green cube and place it on the purple target", ("green cube", "purple target")),
        ("push the red cube to the purple target", ("red cube", "purple target")),
        ("put the black bowl on the plate", ("black bowl", "plate")),
        ("pick up the alphabet soup and place it in the basket", ("alphabet soup", "basket")),
        ("open the top drawer of the cabinet", ("top drawer", None)),
        ("turn on the stove", ("stove", None)),
    ],
)
def test_instruction_names_target_and_place(text, want):
    assert parse_instruction(text) == want


def test_backprojection_inverts_projection():
    points, valid = backproject_depth(scene(), K)
    assert not valid[:2].any() and valid[2:].all()
    p = points[25, 35]  # pixel centre (u, v) = (35.5, 25.5) at z = 0.72
    np.testing.assert_allclose(p, [(35.5 - 32) / 80 * 0.72, (25.5 - 32) / 80 * 0.72, 0.72])


def test_ransac_plane_ignores_outliers_and_faces_the_camera():
    rng = np.random.default_rng(1)
    xy = rng.uniform(-0.3, 0.3, (300, 2))
    table = np.column_stack([xy, 0.9 + 0.2 * xy[:, 1]])  # tilted plane z = 0.9 + 0.2 y
    clutter = rng.uniform([-0.3, -0.3, 0.5], [0.3, 0.3, 0.8], (100, 3))
    plane = fit_plane(np.concatenate([table, clutter]))
    want = np.array([0.0, 0.2, -1.0]) / np.linalg.norm([0.0, 0.2, -1.0])  # towards the camera (-z)
    np.testing.assert_allclose(plane.normal, want, atol=1e-6)
    np.testing.assert_allclose(plane.height(table), 0.0, atol=1e-9)
    assert (plane.height(clutter) > 0).all()  # nearer the camera than the plane = above it
    assert fit_plane(table[:5]) is None


def test_detector_box_becomes_the_points_above_the_surface():
    points, valid = backproject_depth(scene(), K)
    mask = box_to_mask((27.0, 17.0, 43.0, 33.0), points, valid, ring_width=4, min_height_m=0.01)
    want = np.zeros((64, 64), bool)
    want[20:30, 30:40] = True
    np.testing.assert_array_equal(mask, want)  # the surface inside the box is not the object
    assert box_to_mask((0.0, 40.0, 20.0, 60.0), points, valid, 4, 0.01) is None  # flat surface only
    assert box_to_mask((70.0, 70.0, 90.0, 90.0), points, valid, 4, 0.01) is None  # off the image


def test_an_occluder_inside_the_box_is_cut_off():
    depth = scene()
    depth[16:22, 34:38] = 0.60  # something 12 cm nearer, hiding the top middle of the box
    points, valid = backproject_depth(depth, K)
    mask = box_to_mask((27.0, 15.0, 43.0, 33.0), points, valid, ring_width=4, min_height_m=0.01)
    want = np.zeros((64, 64), bool)
    want[20:30, 30:40] = True
    want[16:22, 34:38] = False
    np.testing.assert_array_equal(mask, want)  # the largest connected surface: the object's visible part


def test_segmentation_labels_follow_the_instruction():
    instruction = "pick up the green cube and place it on the purple target"
    reach = "move the gripper to the purple target"
    labels = {instruction: ["red cube", "green cube", "yellow cube"], reach: []}
    seg = np.zeros((4, 4), np.uint8)
    seg[1, 1], seg[2, 2] = 1, 2
    loc = SegmentationLocator(labels)
    np.testing.assert_array_equal(np.argwhere(loc.mask(seg, "green cube", instruction)), [[2, 2]])
    assert loc.mask(seg, "yellow cube", instruction) is None  # not in view
    assert loc.mask(seg, "gripper", reach) is None  # reach: no object
    with pytest.raises(ValueError, match="segmentation.labels"):
        loc.mask(seg, "plate", "stack the plates")  # an instruction the dataset names no labels for
    with pytest.raises(ValueError, match="names 2 of"):
        SegmentationLocator(["cube", "cube"]).mask(seg, "cube", "lift the cube")


@pytest.fixture(scope="module")
def tiny_owlv2(tmp_path_factory):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import (
        Owlv2Config,
        Owlv2ForObjectDetection,
        Owlv2ImageProcessor,
        Owlv2Processor,
        PreTrainedTokenizerFast,
    )

    words = [
        "<unk>",
        "<pad>",
        "<s>",
        "</s>",
        "red",
        "green",
        "yellow",
        "cube",
        "purple",
        "target",
        "black",
        "bowl",
    ]
    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=tok, unk_token="<unk>", pad_token="<pad>", bos_token="<s>", eos_token="</s>"
    )
    cfg = Owlv2Config(
        text_config={
            "vocab_size": len(words),
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 1,
            "num_attention_heads": 2,
            "max_position_embeddings": 16,
            "pad_token_id": 1,
            "bos_token_id": 2,
            "eos_token_id": 3,
        },
        vision_config={
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 1,
            "num_attention_heads": 2,
            "image_size": 64,
            "patch_size": 16,
        },
        projection_dim=32,
    )
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("owlv2")
    Owlv2ForObjectDetection(cfg).save_pretrained(folder)
    Owlv2Processor(
        image_processor=Owlv2ImageProcessor(size={"height": 64, "width": 64}), tokenizer=tokenizer
    ).save_pretrained(folder)
    return str(folder)


def test_open_vocabulary_detector_by_path(tiny_owlv2):
    loc = DetectorLocator(tiny_owlv2, threshold=0.0, ring_fraction=0.05, min_height_m=0.01)
    assert loc.model_type == "owlv2"
    rgb = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    found = loc.detect(rgb, ["red cube", "purple target"])  # both phrases in one pass
    assert len(found) == 2
    for box, score in found:
        assert len(box) == 4 and 0.0 <= score <= 1.0
        assert box[0] <= box[2] and box[1] <= box[3]
    # The sigmoid scores are never above 1: nothing passes a threshold above it.
    assert DetectorLocator(tiny_owlv2, 1.01, 0.05, 0.01).detect(rgb, ["red cube"]) == [None]
    points, valid = backproject_depth(scene(), K)
    np.testing.assert_allclose(box_centre_point((27.0, 17.0, 43.0, 33.0), points, valid)[2], 0.72)
    assert np.isnan(box_centre_point((0.0, 0.0, 64.0, 1.0), points, valid)).all()  # only invalid depth


def test_unknown_detector_is_a_clear_error(tmp_path):
    with pytest.raises(RuntimeError, match="--detector.name"):
        DetectorLocator(str(tmp_path / "missing"), 0.1, 0.05, 0.01)
