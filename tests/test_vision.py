"""Vision baselines: frames, SigLIP embeddings + cache, heads, SmolVLM parser + tiny model, Table 2 rows.

The clips are real .avi files drawn with OpenCV (a coloured disc whose colour and place depend on
the sub-action); the models are tiny, randomly initialised SigLIP and SmolVLM checkpoints saved
with ``save_pretrained`` and loaded through the same code the notebook uses.
"""
from __future__ import annotations

import shutil

import numpy as np
import pandas as pd
import pytest

from rugbot import params as P
from rugbot.features import FEATURE_NAMES, FRAME_COLUMNS
from rugbot.taxonomy import ABBREVS, NAMES
from rugbot.vision import frames as F
from rugbot.vision import heads as H
from rugbot.vision import siglip, smolvlm
from rugbot.vision.weights import WeightsError, WeightsMissing

N_PER_LABEL = 8          # frames per sub-action segment
SIZE = (96, 72)          # frame width, height
CLIP_SPLITS = {"c0": "train", "c1": "train", "c2": "train", "c3": "val", "c4": "test"}
COLOURS = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0), (255, 0, 255), (0, 255, 255), (255, 255, 255)]


def _draw(label: int, rng) -> np.ndarray:
    import cv2

    img = np.full((SIZE[1], SIZE[0], 3), 40, np.uint8)
    img = np.clip(img + rng.integers(0, 20, img.shape), 0, 255).astype(np.uint8)
    cx = 10 + label * 12 + int(rng.integers(-2, 3))
    cv2.circle(img, (cx, 36 + int(rng.integers(-3, 4))), 8, COLOURS[label], -1)
    cv2.rectangle(img, (label * 13, 2), (label * 13 + 10, 12), (200, 200, 200), -1)
    return img   # RGB


@pytest.fixture(scope="session")
def clips(tmp_path_factory):
    """Five labelled clips (real MJPG .avi files) and their frame table."""
    import cv2

    d = tmp_path_factory.mktemp("clips")
    rng = np.random.default_rng(0)
    rows, recs = [], []
    for ci, (clip, split) in enumerate(CLIP_SPLITS.items()):
        path = d / f"{clip}.avi"
        vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20, SIZE)
        assert vw.isOpened()
        labels = np.repeat(np.roll(np.arange(7), ci), N_PER_LABEL)
        for f, lab in enumerate(labels):
            vw.write(cv2.cvtColor(_draw(int(lab), rng), cv2.COLOR_RGB2BGR))
            feats = np.zeros(len(FEATURE_NAMES), np.float32)
            feats[0], feats[1] = lab / 6 + rng.normal(0, 0.02), rng.random()
            rows.append(["real", "recorded", clip, f, split, int(lab), *feats])
        vw.release()
        recs.append({"clip": clip, "video": str(path), "split": split, "excluded": False})
    ft = pd.DataFrame(rows, columns=list(FRAME_COLUMNS))
    sim = ft.iloc[:20].copy()
    sim["domain"], sim["source"], sim["episode"], sim["split"] = "sim", "sim", "e0", "train"
    ft = pd.concat([sim, ft], ignore_index=True)
    return ft, pd.DataFrame(recs)


@pytest.fixture(scope="session")
def tiny_siglip(tmp_path_factory):
    import torch
    from transformers import SiglipConfig, SiglipImageProcessorPil, SiglipModel

    d = tmp_path_factory.mktemp("weights") / "siglip-tiny"
    cfg = SiglipConfig(
        text_config=dict(vocab_size=64, hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                         num_attention_heads=2, max_position_embeddings=16),
        vision_config=dict(image_size=32, patch_size=8, hidden_size=32, intermediate_size=64,
                           num_hidden_layers=2, num_attention_heads=2))
    torch.manual_seed(0)
    SiglipModel(cfg).save_pretrained(d)
    SiglipImageProcessorPil(size={"height": 32, "width": 32}).save_pretrained(d)
    return d


@pytest.fixture(scope="session")
def tiny_smolvlm(tmp_path_factory):
    """A tiny SmolVLM (Idefics3 family): 1-layer vision tower, 2-layer Llama, a byte-level BPE tokenizer trained here."""
    import torch
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast, SmolVLMConfig, SmolVLMForConditionalGeneration, SmolVLMImageProcessorPil
    from transformers.models.smolvlm.processing_smolvlm import DEFAULT_CHAT_TEMPLATE

    d = tmp_path_factory.mktemp("weights") / "smolvlm-tiny"
    special = ["<|endoftext|>", "<|im_start|>", "<end_of_utterance>", "<image>", "<fake_token_around_image>",
               "<global-img>"] + [f"<row_{r}_col_{c}>" for r in range(1, 4) for c in range(1, 4)]
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    tok.train_from_iterator([smolvlm.PROMPT, " ".join(NAMES), "User: Assistant:"], trainers.BpeTrainer(
        vocab_size=400, special_tokens=special, initial_alphabet=pre_tokenizers.ByteLevel.alphabet()))
    t = PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<|im_start|>", eos_token="<end_of_utterance>",
                                pad_token="<|endoftext|>", unk_token="<|endoftext|>",
                                extra_special_tokens={"image_token": "<image>", "fake_image_token": "<fake_token_around_image>",
                                                      "global_image_token": "<global-img>"})
    t.chat_template = DEFAULT_CHAT_TEMPLATE
    t.save_pretrained(d)
    cfg = SmolVLMConfig(
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                           image_size=32, patch_size=8),
        text_config=dict(model_type="llama", vocab_size=len(t), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                         num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=1024),
        scale_factor=2, image_token_id=t.convert_tokens_to_ids("<image>"))
    torch.manual_seed(0)
    SmolVLMForConditionalGeneration(cfg).save_pretrained(d)
    SmolVLMImageProcessorPil(do_image_splitting=False, size={"longest_edge": 32},
                             max_image_size={"longest_edge": 32}).save_pretrained(d)
    return d


def _params(siglip_dir, smolvlm_dir, **kw):
    p = P.load("quick")
    vision = p.vision.model_copy(update=dict(siglip_dir=str(siglip_dir), smolvlm_dir=str(smolvlm_dir), probe_frames=120,
                                             fusion_frames=130, smolvlm_frames=5, **kw))
    return p.model_copy(update={"vision": vision})


# ------------------------------------------------------------------------------------------ frames
def test_sampling_is_strided_nested_and_real_only(clips):
    ft, cl = clips
    fr = F.sample_frames(ft, cl, 100, 120, eval_test=True)
    again = F.sample_frames(ft, cl, 100, 120, eval_test=True)
    pd.testing.assert_frame_equal(fr, again)
    assert set(fr["domain"]) == {"real"}
    tv = fr[fr["split"] != "test"]
    assert tv["probe"].sum() == 100 and tv["fusion"].sum() == 120
    assert (tv["fusion"] | ~tv["probe"]).all()            # probe frames are inside the fusion sample
    per_clip = tv[tv["probe"]].groupby("episode").size()
    assert per_clip.max() - per_clip.min() <= 1            # evenly spread over the 4 train/val clips
    assert len(fr[fr["split"] == "test"]) == round(56 * 120 / 224)
    # a smaller fusion sample is a subset of the probe sample; an excluded clip is never sampled
    small = F.sample_frames(ft, cl, 100, 50, eval_test=False)
    assert small["fusion"].sum() == 50 and (small["probe"] | ~small["fusion"]).all()
    cl2 = cl.assign(excluded=cl["clip"] == "c1")
    assert "c1" not in set(F.sample_frames(ft, cl2, 100, 100)["episode"])
    smoke = F.smoke_frames(ft, cl, 5, "val")
    assert len(smoke) == 5 and set(smoke["split"]) == {"val"} and smoke["frame"].is_monotonic_increasing


def test_decode_failures_are_skipped_and_counted(clips, tmp_path):
    ft, cl = clips
    broken = tmp_path / "broken.avi"
    broken.write_bytes(b"not a video at all" * 100)
    fr = F.sample_frames(ft, cl, 20, 20, eval_test=False).head(6).copy()
    fr.loc[fr.index[:2], "video"] = str(broken)
    extra = fr.iloc[[2]].assign(frame=10_000)               # past the end of a good video
    fr = pd.concat([fr, extra], ignore_index=True)
    rep = F.DecodeReport()
    got = list(F.iter_frames(fr, rep))
    assert [p for p, _ in got] == [2, 3, 4, 5]
    assert all(img.shape == (SIZE[1], SIZE[0], 3) and img.dtype == np.uint8 for _, img in got)
    assert rep.requested == 7 and len(rep.skipped) == 3
    assert "cannot be opened" in rep.skipped[0] and "past the end" in rep.skipped[2]
    assert rep.line().startswith("4/7 frames decoded; 3 skipped")
    # the decoded colours are the drawn ones (RGB, not BGR): label 0 is a red disc
    img = dict(got)[2]
    lab = int(fr.loc[2, "label"])
    cx = 10 + lab * 12
    assert np.abs(img[36, cx].astype(int) - np.array(COLOURS[lab])).max() < 60


# ------------------------------------------------------------------------------------------ SigLIP
def test_siglip_embeddings_shape_cache_and_value(clips, tiny_siglip, tmp_out):
    import torch
    from transformers import SiglipModel

    ft, cl = clips
    fr = F.sample_frames(ft, cl, 30, 30, eval_test=False)
    before = siglip.FORWARD_BATCHES
    e1 = siglip.embeddings(tiny_siglip, fr, batch_size=8, progress=False)
    assert e1.X.shape == (30, 32) and e1.X.dtype == np.float32 and e1.ok.all() and not e1.cached
    assert siglip.FORWARD_BATCHES - before == 4             # ceil(30 / 8) batches
    e2 = siglip.embeddings(tiny_siglip, fr, batch_size=8, progress=False)
    assert e2.cached and siglip.FORWARD_BATCHES - before == 4   # second call did not run the model
    np.testing.assert_array_equal(e1.X, e2.X)
    # the embedding is SigLIP's image feature (vision tower's pooled output) of the processed frame
    enc = siglip.SiglipEncoder(tiny_siglip)
    img = next(F.iter_frames(fr.head(1)))[1]
    full = SiglipModel.from_pretrained(tiny_siglip, local_files_only=True).eval()
    with torch.inference_mode():
        ref = full.get_image_features(pixel_values=enc.processor(images=[img], return_tensors="pt")["pixel_values"])
    ref = getattr(ref, "pooler_output", ref)
    np.testing.assert_allclose(e1.X[0], ref[0].numpy(), rtol=1e-4, atol=1e-5)
    # other frames -> a different cache entry
    e3 = siglip.embeddings(tiny_siglip, fr.head(5), batch_size=8, progress=False)
    assert not e3.cached and e3.X.shape == (5, 32)


def test_weights_missing_wrong_or_broken_give_one_line(tiny_siglip, tiny_smolvlm, tmp_path):
    with pytest.raises(WeightsMissing, match="weights not present"):
        siglip.SiglipEncoder(tmp_path / "nowhere")
    with pytest.raises(WeightsError) as e:                  # the SmolVLM directory is not a SigLIP
        siglip.SiglipEncoder(tiny_smolvlm)
    assert str(tiny_smolvlm) in str(e.value) and "google/siglip-base-patch16-224" in str(e.value)
    assert "'smolvlm'" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(WeightsError, match="SmolVLM2-256M-Video-Instruct"):
        smolvlm.SmolVLM(tiny_siglip)
    bad = tmp_path / "broken"
    shutil.copytree(tiny_siglip, bad)
    blob = (bad / "model.safetensors").read_bytes()
    (bad / "model.safetensors").write_bytes(blob[: len(blob) // 3])
    with pytest.raises(WeightsError) as e:
        siglip.SiglipEncoder(bad)
    assert str(bad) in str(e.value) and "weights failed to load" in str(e.value) and "\n" not in str(e.value)
    (bad / "config.json").write_text("{not json")
    with pytest.raises(WeightsError, match="config.json is not valid JSON"):
        siglip.SiglipEncoder(bad)


# ------------------------------------------------------------------------------------------ heads
def test_heads_learn_a_separable_problem():
    rng = np.random.default_rng(0)
    centres = rng.normal(0, 3, (7, 768))
    y = np.repeat(np.arange(7), 40)
    X = centres[y] + rng.normal(0, 1, (len(y), 768))
    kin = np.zeros((len(y), 13), np.float32)
    kin[:, 0] = y / 6
    idx = rng.permutation(len(y))
    tr, te = idx[:200], idx[200:]
    for kind, feats in (("linear", X), ("mlp", X), ("fusion", H.fuse(X, kin))):
        head, _ = H.fit(H.make_head(kind, max_iter=300, mlp_max_iter=200), feats[tr], y[tr])
        assert H.score(head, feats[te], y[te]) > 0.95, kind
    assert H.fuse(X, kin).shape == (280, 781)
    # labels that carry no signal -> near chance, so the test can fail
    head, _ = H.fit(H.make_head("linear"), X[tr], rng.permutation(y[tr]))
    assert H.score(head, X[te], y[te]) < 0.5
    with pytest.raises(ValueError, match="unknown head"):
        H.make_head("svm")


# ------------------------------------------------------------------------------------------ SmolVLM
@pytest.mark.parametrize("text,label", [
    *[(n, i) for i, n in enumerate(NAMES)],
    *[(a, i) for i, a in enumerate(ABBREVS)],
    *[(n.lower() + ".", i) for i, n in enumerate(NAMES)],
    ("Answer: LOOP_L", 2), ("loop right", 1), ("Loop-L", 2), ("The person is pulling the yarn.", 3),
    ("ADVANCE\nUser:", 5), (" grasp", 0), ("The hook is in RS.", 6),
])
def test_parse_answer_maps_labels(text, label):
    assert smolvlm.parse_answer(text) == label


@pytest.mark.parametrize("junk", ["", "LOOP", "I don't know.", "GRASP or PULL", "lr", "ad", "!!!", "a knot", None,
                                  "GRASP, LOOP_R, LOOP_L, PULL, BEAT, ADVANCE, RESET", "3"])
def test_parse_answer_rejects_junk(junk):
    assert smolvlm.parse_answer(junk) is None


def test_smolvlm_tiny_model_end_to_end(clips, tiny_smolvlm, tmp_out):
    ft, cl = clips
    smoke = F.smoke_frames(ft, cl, 3, "val")
    vlm = smolvlm.SmolVLM(tiny_smolvlm, max_new_tokens=4)
    x = vlm.inputs(next(F.iter_frames(smoke))[1])
    assert int((x["input_ids"] == vlm.model.config.image_token_id).sum()) == vlm.image_seq_len == 4
    ans, rep = smolvlm.answers(tiny_smolvlm, smoke, max_new_tokens=4, progress=False)
    assert len(ans) == 3 and all(isinstance(a, str) for a in ans) and rep.decoded == 3
    again, _ = smolvlm.answers(tiny_smolvlm, smoke, max_new_tokens=4, progress=False)
    assert again == ans                                      # greedy + cached


def test_idefics3_checkpoint_runs_through_the_same_path(clips, tiny_smolvlm, tmp_path):
    """SmolVLM is an Idefics3 variant; an Idefics3 checkpoint loads and answers through the same code."""
    import torch
    from transformers import AutoTokenizer, Idefics3Config, Idefics3ForConditionalGeneration, Idefics3ImageProcessorPil

    d = tmp_path / "idefics3-tiny"
    t = AutoTokenizer.from_pretrained(tiny_smolvlm, local_files_only=True)
    t.save_pretrained(d)
    cfg = Idefics3Config(
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                           image_size=32, patch_size=8),
        text_config=dict(model_type="llama", vocab_size=len(t), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                         num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=1024),
        scale_factor=2, image_token_id=t.convert_tokens_to_ids("<image>"))
    torch.manual_seed(1)
    Idefics3ForConditionalGeneration(cfg).save_pretrained(d)
    Idefics3ImageProcessorPil(do_image_splitting=False, size={"longest_edge": 32},
                              max_image_size={"longest_edge": 32}).save_pretrained(d)
    vlm = smolvlm.SmolVLM(d, max_new_tokens=3)
    assert type(vlm.model).__name__ == "Idefics3ForConditionalGeneration"
    ft, cl = clips
    img = next(F.iter_frames(F.smoke_frames(ft, cl, 1, "val")))[1]
    assert isinstance(vlm.answer(img), str)


# ------------------------------------------------------------------------------------------ Table 2
def test_table2_rows_with_tiny_weights(clips, tiny_siglip, tiny_smolvlm, tmp_out):
    from rugbot import vision

    ft, cl = clips
    vis = vision.run(_params(tiny_siglip, tiny_smolvlm), ft, cl, progress=False)
    t = vis.table
    assert list(t.columns) == list(vision.COLUMNS)
    val = t[t["Split"] == "val*"].set_index("Model")
    assert list(val.index) == ["SigLIP + Linear", "SigLIP + MLP", "Fusion (SigLIP+kin)", "HOG + Linear (offline appearance)"]
    assert val.loc["SigLIP + Linear", "Input"] == "32-d" and val.loc["Fusion (SigLIP+kin)", "Input"] == "45-d"
    assert val.loc["SigLIP + Linear", "Paper F1"] == 0.670 and val.loc["Fusion (SigLIP+kin)", "Paper F1"] == 0.709
    n_train_probe = int(((vis.frames["split"] == "train") & vis.frames["probe"]).sum())
    assert val.loc["SigLIP + Linear", "Train windows"] == n_train_probe
    assert val.loc["Fusion (SigLIP+kin)", "Train windows"] > n_train_probe
    assert t["Status"].str.startswith("run").all(), t
    assert t["F1"].between(0, 1).all()
    # the drawn disc is easy for HOG; fusion has hook_x = label / 6 -> near perfect
    assert val.loc["HOG + Linear (offline appearance)", "F1"] > 0.8
    assert val.loc["Fusion (SigLIP+kin)", "F1"] > 0.8
    smoke = t[t["Model"] == "SmolVLM zero-shot"].iloc[0]
    assert smoke["Split"].startswith("val†") and smoke["Paper F1"] == 0.035
    assert len(vis.answers) == 5 and set(vis.answers.columns) >= {"clip", "frame", "true", "answer", "parsed", "correct"}
    assert (t["Split"] == "test").sum() == 4
    shown = vision.smolvlm_answers(_params(tiny_siglip, tiny_smolvlm), ft, cl, progress=False)
    pd.testing.assert_frame_equal(shown, vis.answers)
    from rugbot.tables.table2 import merge_table2
    m = merge_table2(pd.DataFrame(columns=["Group", "Model", "Input", "Train windows", "Test macro-F1",
                                           "Val macro-F1", "Paper F1"]), vis).set_index("Model")
    assert len(m) == 5 and m.loc["SmolVLM zero-shot", "Status"].startswith("run; val† (5-frame smoke test)")
    assert m.loc["SigLIP + MLP", "Val macro-F1"] == val.loc["SigLIP + MLP", "F1"]


def test_table2_rows_without_weights_marks_rows_not_run(clips, tmp_path, tmp_out):
    from rugbot import vision

    ft, cl = clips
    t = vision.table2_rows(_params(tmp_path / "no-siglip", tmp_path / "no-smolvlm", eval_test=False), ft, cl, progress=False)
    assert (t["Split"] != "test").all()
    status = dict(zip(t["Model"], t["Status"]))
    for m in ("SigLIP + Linear", "SigLIP + MLP", "Fusion (SigLIP+kin)"):
        assert status[m] == f"not run (weights not present: {tmp_path / 'no-siglip'})"
    assert status["SmolVLM zero-shot"] == f"not run (weights not present: {tmp_path / 'no-smolvlm'})"
    hog = t[t["Model"].str.startswith("HOG")].iloc[0]
    assert hog["Status"] == "run (not in the paper)" and hog["F1"] > 0.8 and np.isnan(hog["Paper F1"])
    assert t.loc[t["Model"] != hog["Model"], "F1"].isna().all()
    from rugbot.report import write_table
    csv, md = write_table(t, "table2_vision", tmp_out)
    assert "<NA>" not in md.read_text() and "nan" not in md.read_text().lower()
    back = pd.read_csv(csv)
    assert list(back["Model"]) == list(t["Model"]) and back["Train windows"].isna().sum() == 4


# ------------------------------------------------------------------------------------------ HOG
def test_hog_descriptor_hand_computed_cases():
    from rugbot.vision.appearance import HogEncoder, hog, hog_dim

    vert = np.zeros((16, 16))
    vert[:, 8:] = 255                       # vertical edge: gradient along x, 0 deg = half bin 8, half bin 0
    h = hog(vert).reshape(4, 9)
    np.testing.assert_allclose(h[:, 0], h[:, 8])
    assert h[:, 1:8].max() == 0 and h[:, 0].min() > 0.3
    horiz = vert.T.copy()                   # horizontal edge: gradient along y, 90 deg = centre of bin 4
    h = hog(horiz).reshape(4, 9)
    assert np.count_nonzero(h.sum(0)) == 1 and h[:, 4].min() > 0.3
    diag = np.fromfunction(lambda y, x: 255.0 * (x + y > 15), (16, 16))   # 45 deg: 3/4 to bin 2 (50), 1/4 to bin 1 (30)
    g = hog(diag).reshape(4, 9)
    h = g.sum(0)
    assert h[2] == h.max() and h[1] > h[[0, 3, 4, 5, 6, 7]].max()
    assert np.isfinite(hog(np.zeros((16, 16)))).all()           # flat image: no division by zero
    enc = HogEncoder((128, 96))
    out = enc([np.zeros((72, 96, 3), np.uint8), np.full((240, 320, 3), 128, np.uint8)])
    assert out.shape == (2, hog_dim((128, 96))) == (2, 5940) and out.dtype == np.float32


def test_wrong_weights_dir_is_marked_with_its_reason(clips, tiny_siglip, tiny_smolvlm, tmp_out):
    from rugbot import vision

    ft, cl = clips
    t = vision.table2_rows(_params(tiny_smolvlm, tiny_siglip, eval_test=False), ft, cl, progress=False)   # swapped
    status = dict(zip(t["Model"], t["Status"]))
    assert status["SigLIP + Linear"].startswith(f"not run ({tiny_smolvlm}: holds model_type 'smolvlm', expected google/siglip")
    assert status["SmolVLM zero-shot"].startswith(f"not run ({tiny_siglip}: holds model_type 'siglip', expected HuggingFaceTB/SmolVLM2")
    assert status["HOG + Linear (offline appearance)"] == "run (not in the paper)"


def test_clips_in_any_shape_and_bad_clip_records(clips):
    ft, cl = clips
    as_map = F.video_table(dict(zip(cl["clip"], cl["video"])))
    as_records = F.video_table(cl.to_dict("records"))
    assert list(as_map["episode"]) == list(as_records["episode"]) == list(cl["clip"])
    assert as_records["excluded"].dtype == bool and not as_map["excluded"].any()
    with pytest.raises(F.FramesError, match=r"clips\[0\]: needs a clip name"):
        F.video_table([{"path_to": "x.avi"}])
    with pytest.raises(F.FramesError, match="no real train/val frames"):
        F.sample_frames(ft[ft["domain"] == "sim"], cl, 10, 10)


def test_merge_into_the_kinematic_table2(clips, tmp_path, tmp_out):
    """The vision rows replace the placeholders table2_kinematic keeps; HOG goes after them."""
    from rugbot import vision
    from rugbot.paper import VISION_ROWS
    from rugbot.tables.table2 import merge_table2

    ft, cl = clips
    vis = vision.run(_params(tmp_path / "none", tmp_path / "none2"), ft, cl, progress=False)
    cols = ["Group", "Model", "Input", "Train windows", "Test macro-F1", "95% CI", "Val macro-F1", "Paper F1"]
    kin = pd.DataFrame([["Kinematic (Group A)", "Transformer", "[11,13]", 1000, 0.8, "0.7–0.9", 0.82, 0.88]]
                       + [["Vision (Group C)", m, "", None, np.nan, "see the vision section (not run here)", np.nan, 0.5]
                          for m in VISION_ROWS]
                       + [["Sim-to-real (Group E)", "Transformer (sim-only)", "[11,13]", 900, 0.1, "", 0.1, 0.112]], columns=cols)
    m = merge_table2(kin, vis)
    assert list(m.columns) == cols + ["Status"]
    assert list(m["Model"]) == ["Transformer", *VISION_ROWS, "HOG + Linear (offline appearance)", "Transformer (sim-only)"]
    assert m.loc[0, "Status"] == "run" and m.loc[0, "Test macro-F1"] == 0.8
    hog = m.iloc[5]
    t = vis.table
    assert hog["Val macro-F1"] == t[(t.Model == hog.Model) & (t.Split == "val*")]["F1"].iloc[0]
    assert hog["Test macro-F1"] == t[(t.Model == hog.Model) & (t.Split == "test")]["F1"].iloc[0]
    assert hog["Train windows"] > 0 and hog["Group"] == "Vision (Group C)"
    assert m.iloc[1]["Status"].startswith("not run (weights not present") and m.iloc[1]["95% CI"] == "not run"
    lo, hi = vis.ci["HOG + Linear (offline appearance)"]          # one test clip: the interval is the point
    assert hog["95% CI"] == f"{lo:.3f}–{hi:.3f}" and abs(lo - hog["Test macro-F1"]) < 1e-9
    assert m.iloc[1]["Paper F1"] == 0.670 and m.iloc[1]["Input"] == "768-d"


def test_weights_are_found_in_the_hugging_face_cache_too(tmp_path, monkeypatch):
    """`hf download` without --local-dir puts a checkpoint in the hub cache; it is used when
    weights/ lacks it, and weights/ wins when both exist."""
    from rugbot.vision.weights import HUB_REPOS, locate
    cache = tmp_path / "hub"
    snap = cache / "models--google--siglip-base-patch16-224" / "snapshots" / "0123abc"
    snap.mkdir(parents=True)
    (snap / "config.json").write_text("{}")
    (cache / "models--google--siglip-base-patch16-224" / "refs").mkdir()
    (cache / "models--google--siglip-base-patch16-224" / "refs" / "main").write_text("0123abc")
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    import importlib

    import huggingface_hub.constants
    importlib.reload(huggingface_hub.constants)          # the hub reads its cache location at import
    try:
        missing = tmp_path / "weights" / "siglip-base-patch16-224"
        assert locate(missing, HUB_REPOS["siglip"]) == snap
        assert locate(missing, HUB_REPOS["smolvlm"]) == missing     # not cached: the configured dir
        missing.mkdir(parents=True)
        assert locate(missing, HUB_REPOS["siglip"]) == missing      # a local copy wins
    finally:
        monkeypatch.delenv("HF_HUB_CACHE")
        importlib.reload(huggingface_hub.constants)
