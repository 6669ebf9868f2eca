"""SmolVLM zero-shot (paper §2.5): ``SmolVLM2-256M-Video-Instruct`` asked for the sub-action of one frame.

No task-specific training. Each frame goes in as one image with :data:`PROMPT` (the seven
sub-actions with one-line definitions); greedy decoding; the answer is parsed to a label by
:func:`parse_answer` (unparseable -> counted wrong, and shown).

Inputs are assembled the way ``SmolVLMProcessor`` does -- the chat template, then each
``<image>`` expanded to ``<fake_token_around_image><global-img><image>*image_seq_len...`` with
the row/column tiles of the image processor (``transformers.models.smolvlm.processing_smolvlm.
get_image_prompt_string``) -- from the tokenizer and image processor directly, because
``SmolVLMProcessor`` itself refuses to load without the optional ``num2words`` package (used
only for video timestamps), which this environment does not have.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from rugbot.taxonomy import ABBREVS, CLASSES, NAMES
from rugbot.vision import weights as W

EXPECTED = "HuggingFaceTB/SmolVLM2-256M-Video-Instruct (a SmolVLM / Idefics3 checkpoint with its tokenizer and preprocessor_config.json)"
MODEL_TYPES = ("smolvlm", "idefics3")

PROMPT = (
    "This is one frame of an overhead video of a person tying a Turkish (Ghiordes) knot on a small loom: "
    "a crochet hook, red yarn and pairs of white vertical warp threads. "
    "Which sub-action is happening in this frame? The seven sub-actions are:\n"
    + "".join(f"{c.name}: {c.description}\n" for c in CLASSES)
    + "Answer with exactly one label from: " + ", ".join(NAMES) + "."
)

# Whole-word patterns, matched case-insensitively on the answer: full names (with _, -, space or
# nothing between LOOP and R/L, and RIGHT/LEFT spelled out) and their inflections.
_NAME_PATTERNS = {
    0: r"GRASP(?:S|ED|ING)?",
    1: r"LOOP[\s_\-]*(?:R|RIGHT)",
    2: r"LOOP[\s_\-]*(?:L|LEFT)",
    3: r"PULL(?:S|ED|ING)?",
    4: r"BEAT(?:S|ING)?",
    5: r"ADVANC(?:E|ES|ED|ING)",
    6: r"RESET(?:S|TING)?",
}
_NAMES_RE = {k: re.compile(rf"(?<![A-Z0-9]){p}(?![A-Z0-9])", re.IGNORECASE) for k, p in _NAME_PATTERNS.items()}
# The FSM abbreviations (GR, LR, ...) count only in capitals, so English words ("ad", "pl") are not labels.
_ABBREV_RE = {i: re.compile(rf"(?<![A-Za-z0-9]){a}(?![A-Za-z0-9])") for i, a in enumerate(ABBREVS)}


def parse_answer(text: str) -> int | None:
    """The label an answer names, or None when it names none or more than one (counted wrong).

    ``"LOOP_R"``, ``"loop r"``, ``"Loop-Right."``, ``"Answer: PULL"``, ``"LR"`` -> a label;
    ``"LOOP"``, ``"I don't know"``, ``"GRASP or PULL"`` -> None.
    """
    if not isinstance(text, str):
        return None
    found = {k for k, rx in _NAMES_RE.items() if rx.search(text)}
    found |= {k for k, rx in _ABBREV_RE.items() if rx.search(text)}
    return found.pop() if len(found) == 1 else None


class SmolVLM:
    """A loaded SmolVLM and its tokenizer / image processor; ``vlm.answer(rgb) -> str``."""

    def __init__(self, model_dir: str | Path, max_new_tokens: int = 12):
        import torch
        from transformers import AutoImageProcessor, AutoModelForImageTextToText, AutoTokenizer

        self.model_dir = Path(model_dir)
        self.max_new_tokens = max_new_tokens
        W.read_config(self.model_dir, EXPECTED, MODEL_TYPES)
        with W.offline():
            try:
                self.tokenizer = AutoTokenizer.from_pretrained(self.model_dir, local_files_only=True)
            except Exception as e:  # noqa: BLE001 - any failure is reported in one line
                raise W.broken(self.model_dir, "tokenizer", EXPECTED, e) from None
            try:
                self.image_processor = AutoImageProcessor.from_pretrained(self.model_dir, local_files_only=True)
            except Exception as e:  # noqa: BLE001
                raise W.broken(self.model_dir, "image processor (preprocessor_config.json)", EXPECTED, e) from None
            try:
                self.model, info = AutoModelForImageTextToText.from_pretrained(
                    self.model_dir, local_files_only=True, output_loading_info=True, dtype=torch.float32)
            except Exception as e:  # noqa: BLE001
                raise W.broken(self.model_dir, "weights", EXPECTED, e) from None
        missing = [k for k in info.get("missing_keys", []) if k and "lm_head" not in k]
        if missing:
            raise W.WeightsError(f"{self.model_dir}: weights lack {len(missing)} tensor(s) (e.g. {sorted(missing)[0]}); expected {EXPECTED}")
        self.model.eval().requires_grad_(False)
        c = self.model.config
        v = c.vision_config
        self.image_seq_len = int((v.image_size // v.patch_size) ** 2 / (c.scale_factor ** 2))
        t = self.tokenizer
        self.image_token = getattr(t, "image_token", None) or "<image>"
        self.fake_token = getattr(t, "fake_image_token", None) or "<fake_token_around_image>"
        self.global_token = getattr(t, "global_image_token", None) or "<global-img>"
        self.chat_template = self._chat_template()

    def _chat_template(self) -> str:
        """The checkpoint's chat template (processor-level file, else the tokenizer's, else transformers' SmolVLM default)."""
        jinja, js = self.model_dir / "chat_template.jinja", self.model_dir / "chat_template.json"
        if jinja.is_file():
            return jinja.read_text()
        if js.is_file():
            return json.loads(js.read_text())["chat_template"]
        if getattr(self.tokenizer, "chat_template", None):
            return self.tokenizer.chat_template
        from transformers.models.smolvlm.processing_smolvlm import DEFAULT_CHAT_TEMPLATE
        return DEFAULT_CHAT_TEMPLATE

    def inputs(self, rgb: np.ndarray, prompt: str = PROMPT) -> dict:
        """Model inputs for one image + prompt, as ``SmolVLMProcessor`` would build them."""
        from transformers.models.smolvlm.processing_smolvlm import get_image_prompt_string

        px = self.image_processor(images=[[rgb]], return_tensors="pt", return_row_col_info=True)
        messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt}]}]
        text = self.tokenizer.apply_chat_template(messages, chat_template=self.chat_template, tokenize=False,
                                                  add_generation_prompt=True)
        image_str = get_image_prompt_string(px["rows"][0][0], px["cols"][0][0], self.image_seq_len,
                                            self.fake_token, self.image_token, self.global_token)
        text = text.replace(self.image_token, image_str, 1)
        enc = self.tokenizer(text, return_tensors="pt", add_special_tokens=False)
        out = {"input_ids": enc["input_ids"], "attention_mask": enc["attention_mask"], "pixel_values": px["pixel_values"]}
        if "pixel_attention_mask" in px:
            out["pixel_attention_mask"] = px["pixel_attention_mask"]
        return out

    def answer(self, rgb: np.ndarray, prompt: str = PROMPT) -> str:
        import torch

        x = self.inputs(rgb, prompt)
        with torch.inference_mode():
            out = self.model.generate(**x, max_new_tokens=self.max_new_tokens, do_sample=False)
        return self.tokenizer.decode(out[0, x["input_ids"].shape[1]:], skip_special_tokens=True).strip()


def answers(model_dir: str | Path, frames, max_new_tokens: int = 12, progress: bool = True) -> tuple[list[str | None], "object"]:
    """Raw answers for every row of ``frames`` (None where the frame did not decode), cached.

    Returns ``(answers, decode report)``; the cache key is the weights' fingerprint, the prompt,
    the decoding budget and the frames.
    """
    from rugbot.progress import bar as tqdm

    from rugbot.cache import cache_dir, write_json
    from rugbot.params import stable_hash
    from rugbot.vision.frames import DecodeReport, frame_identities, iter_frames

    model_dir = Path(model_dir)
    W.read_config(model_dir, EXPECTED, MODEL_TYPES)
    key = stable_hash({"weights": W.fingerprint(model_dir), "prompt": PROMPT, "max_new_tokens": max_new_tokens,
                       "frames": frame_identities(frames)})
    path = cache_dir("smolvlm") / f"answers-{key}.json"
    if path.exists():
        blob = json.loads(path.read_text())
        return blob["answers"], DecodeReport(blob["requested"], blob["skipped"])
    vlm = SmolVLM(model_dir, max_new_tokens=max_new_tokens)
    report = DecodeReport()
    out: list[str | None] = [None] * len(frames)
    for pos, rgb in tqdm(iter_frames(frames, report), total=len(frames), desc="SmolVLM zero-shot",
                         disable=not progress, unit="frame"):
        out[pos] = vlm.answer(rgb)
    write_json(path, {"answers": out, "requested": report.requested, "skipped": report.skipped})
    return out, report
