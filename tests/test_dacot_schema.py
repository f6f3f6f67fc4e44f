import math

import numpy as np
import pytest

from lerobot_gstvla.dacot.schema import (
    DACOT_DIM,
    FIELDS,
    SLICES,
    DaCoT,
    composite_accuracy,
    median_errors,
    parse,
    pearson,
    render,
    render_text,
    thought_errors,
)


def _record() -> DaCoT:
    return DaCoT(
        centroid=(0.15, -0.08, 0.42),
        contact_offset=(0.0, 0.01, -0.03),
        approach_normal=(0.0, -0.6, 0.8),
        object_to_target=(0.12, 0.0, -0.05),
        object_to_table=(0.0, 0.021, 0.0),
        pre_grasp=(0.01, -0.02, 0.1, 0.0, 0.05, -0.1),
        grasp=(0.0, 0.0, 0.05, 0.0, 0.0, 0.0),
        retract=(0.0, -0.1, 0.0, 0.0, 0.0, 1.57),
    )


def test_layout_is_contiguous_and_33_wide():
    assert DACOT_DIM == 33
    assert SLICES["centroid"] == slice(0, 3) and SLICES["retract"] == slice(27, 33)
    covered = np.concatenate([np.arange(DACOT_DIM)[f.slice] for f in FIELDS])
    assert covered.tolist() == list(range(DACOT_DIM))


def test_vector_round_trip_keeps_values_and_validity():
    rec = _record()
    rec.object_to_table = None
    vec, valid = rec.to_vector()
    assert vec.shape == (33,) and valid.dtype == bool
    assert not valid[SLICES["object_to_table"]].any() and valid[SLICES["centroid"]].all()
    back = DaCoT.from_vector(vec, valid)
    assert back.object_to_table is None
    np.testing.assert_allclose(back.retract, rec.retract, atol=1e-6)


def test_render_matches_paper_style_exactly():
    text = render(_record())
    assert text.startswith("target centroid: (0.15, -0.08, 0.42) m; contact offset: (0.00, 0.01, -0.03) m, ")
    assert (
        "object to table: (0.00, 0.02, 0.00) m; waypoints: pre-grasp: [0.01, -0.02, 0.10, 0.00, 0.05, -0.10],"
        in text
    )
    assert text.endswith("retract: [0.00, -0.10, 0.00, 0.00, 0.00, 1.57].")
    assert "-0.00" not in render(DaCoT(centroid=(-0.001, 0.0, 0.5)))


def test_parse_of_render_recovers_record_to_printed_precision():
    rng = np.random.default_rng(0)
    for _ in range(50):
        vec = rng.uniform(-0.8, 0.8, DACOT_DIM).astype(np.float32)
        valid = rng.random(DACOT_DIM) > 0.2
        rec = DaCoT.from_vector(vec, valid)
        result = parse(render(rec))
        assert result.failed == []
        for f in FIELDS:
            want, got = getattr(rec, f.name), getattr(result.record, f.name)
            if want is None:
                assert got is None and f.name in result.missing
            else:
                np.testing.assert_allclose(got, want, atol=0.005 + 1e-6)


def test_ablated_and_invalid_thoughts_are_left_out_of_the_text():
    vec, valid = _record().to_vector()
    valid[SLICES["centroid"]][1] = False  # one invalid entry invalidates the field
    text = render_text(vec, valid, thoughts=("c1", "c2", "c4"))
    assert "target centroid" not in text and "object to" not in text
    assert text.startswith("contact offset:") and "waypoints:" in text
    assert render_text(vec, np.zeros(DACOT_DIM, bool)) == ""


@pytest.mark.parametrize(
    "garbage",
    [
        "",
        "}}{{",
        "target centroid: (0.1, abc, 0.3) m",
        "grasp: [1, 2",
        "target centroid: (1e999, 0, 0)",
        None,
        "\x00" * 40,
    ],
)
def test_parser_survives_garbage_and_reports_failed_fields(garbage):
    result = parse(garbage)
    assert result.record.centroid is None
    if garbage and "target centroid" in garbage:
        assert "centroid" in result.failed


def test_parser_reads_partial_text_and_does_not_confuse_grasp_with_pre_grasp():
    result = parse("waypoints: pre-grasp: [0.1, 0.2, 0.3, 0, 0, 0], grasp: [0.4, 0.5")
    assert result.record.pre_grasp == (0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
    assert result.record.grasp is None and "grasp" in result.failed and "centroid" in result.missing


def test_thought_errors_in_centimetres():
    true = _record()
    pred = DaCoT(**{**true.__dict__, "centroid": (0.18, -0.08, 0.46)})  # 5 cm off
    err = thought_errors(pred, true)
    assert err["c1_cm"] == pytest.approx(5.0)
    assert err["c2_cm"] == pytest.approx(5.0)  # the contact point moves with the centroid
    assert err["c4_cm"] == pytest.approx(0.0)
    assert composite_accuracy(err) == pytest.approx((2 * math.exp(-1.0) + 1.0) / 3)
    assert math.isnan(thought_errors(DaCoT(), true)["c1_cm"])


def test_median_errors_ignore_missing_thoughts():
    rows = [
        {"c1_cm": 1.0, "c2_cm": math.nan, "c4_cm": 2.0},
        {"c1_cm": 3.0, "c2_cm": 4.0, "c4_cm": 6.0},
        {"c1_cm": 8.0, "c2_cm": math.nan, "c4_cm": 4.0},
    ]
    med = median_errors(rows)
    assert med["median_c1_cm"] == 3.0 and med["median_c2_cm"] == 4.0 and med["n_c2_cm"] == 1
    assert med["median_c4_cm"] == 4.0


def test_pearson_matches_hand_values():
    assert pearson([1, 2, 3], [2, 4, 6]) == pytest.approx(1.0)
    assert pearson([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)
    assert pearson([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(0.8)
    assert math.isnan(pearson([1, 1, 1], [1, 2, 3]))
