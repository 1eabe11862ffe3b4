"""Object names from the task instruction: at most four, the target (the object the hand holds) first.

Two backends:

- `lexicon` (offline default): an extensible vocabulary of object nouns, each with synonyms and multi-word
  forms ("spray bottle", "tennis ball"). The instruction is matched longest phrase first, so "spray
  bottle" is one object and not a "bottle". Ordering: a tool named after "with"/"using" comes first (the
  hand holds it), then the direct objects in order of appearance, then destinations named after a
  preposition of place ("into the bowl", "on the plate").
- `qwen-vl`: transformers' Qwen3-VL given the first frame and the instruction, asked for a JSON list of
  names; its answer is parsed robustly (`parse_name_list`).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from dppipe.errors import ConfigError, StageError

MAX_OBJECTS = 4
"""The paper's limit: at most four objects (eight object tokens)."""

# canonical name -> synonyms (all lower case; a synonym may be several words)
DEFAULT_VOCABULARY: dict[str, list[str]] = {
    # containers and receptacles
    "bowl": ["bowls", "dish"],
    "plate": ["plates", "saucer"],
    "cup": ["cups", "mug", "mugs", "glass", "tumbler"],
    "box": ["boxes", "carton", "crate"],
    "basket": ["baskets", "bin", "bins"],
    "dustpan": ["dust pan", "scoop"],
    "container": ["containers", "tray", "trays", "tub"],
    "drawer": ["drawers"],
    "pot": ["pots", "saucepan"],
    "pan": ["frying pan", "skillet"],
    "jar": ["jars"],
    "bag": ["bags", "pouch"],
    "cabinet": ["cupboard", "cabinet door"],
    "lid": ["lids", "cap", "cover"],
    # bottles and tools
    "spray bottle": ["sprayer", "spray can", "spray bottles"],
    "bottle": ["bottles", "flask", "water bottle"],
    "brush": ["brushes", "paint brush", "paintbrush", "toothbrush", "scrub brush", "dust brush"],
    "sponge": ["sponges"],
    "spoon": ["spoons", "ladle"],
    "fork": ["forks"],
    "knife": ["knives"],
    "spatula": ["spatulas", "turner"],
    "scissors": ["pair of scissors"],
    "hammer": ["hammers", "mallet"],
    "screwdriver": ["screwdrivers"],
    "pen": ["pens", "marker", "markers", "pencil", "pencils"],
    "towel": ["towels", "cloth", "rag", "napkin"],
    # toys and food
    "ball": ["balls"],
    "tennis ball": ["tennis balls"],
    "cube": ["cubes", "block", "blocks", "brick", "bricks"],
    "toy": ["toys", "figure", "doll", "stuffed animal", "teddy bear"],
    "apple": ["apples"],
    "banana": ["bananas"],
    "orange": ["oranges"],
    "lemon": ["lemons"],
    "can": ["cans", "soda can", "tin"],
    "plant": ["plants", "flower", "flowers", "pot plant"],
    "beans": ["bean", "seeds", "crumbs", "dust", "debris"],
    # furniture-ish targets for tool tasks
    "table": ["tabletop", "desk", "counter"],
    "door": ["doors"],
    "handle": ["knob", "handles"],
    "laptop": ["notebook computer", "computer"],
    "phone": ["smartphone", "cell phone", "mobile phone"],
    "book": ["books"],
    "remote": ["remote control"],
}

TOOL_PREPOSITIONS = ("with", "using")
PLACE_PREPOSITIONS = ("in", "into", "inside", "on", "onto", "to", "toward", "towards", "at", "over",
                      "under", "beside", "behind", "near", "next to", "on top of", "in front of", "from")
_ARTICLES = {"the", "a", "an", "this", "that", "its", "their", "my", "your", "some"}


def _words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9]+", text.lower())


@dataclass
class Lexicon:
    """A vocabulary of object names with synonyms. `extend` adds entries; matching is longest first."""

    vocabulary: dict[str, list[str]] = field(default_factory=lambda: {k: list(v) for k, v in DEFAULT_VOCABULARY.items()})

    def extend(self, extra: dict[str, Iterable[str]]) -> "Lexicon":
        """A new lexicon with `extra` (canonical -> synonyms) merged in; the original is untouched."""
        vocab = {k: list(v) for k, v in self.vocabulary.items()}
        for name, syns in extra.items():
            canon = " ".join(_words(name))
            if not canon:
                raise ConfigError(f"lexicon entry {name!r} has no letters or digits")
            vocab.setdefault(canon, [])
            vocab[canon] = list(dict.fromkeys(vocab[canon] + [" ".join(_words(s)) for s in syns]))
        return Lexicon(vocab)

    def _phrases(self) -> list[tuple[tuple[str, ...], str]]:
        """(phrase words, canonical), longest phrase first; a phrase maps to one canonical name."""
        table: dict[tuple[str, ...], str] = {}
        for canon, syns in self.vocabulary.items():
            for phrase in [canon, *syns]:
                words = tuple(_words(phrase))
                if words:
                    table.setdefault(words, canon)
        return sorted(table.items(), key=lambda kv: (-len(kv[0]), kv[0]))

    def find(self, instruction: str, limit: int = MAX_OBJECTS) -> list[str]:
        """Canonical object names in `instruction`, target first, at most `limit`."""
        words = _words(instruction)
        phrases = self._phrases()
        hits: list[tuple[int, int, str]] = []  # (start, end, canonical)
        taken = [False] * len(words)
        for phrase, canon in phrases:
            n = len(phrase)
            for i in range(len(words) - n + 1):
                if tuple(words[i : i + n]) == phrase and not any(taken[i : i + n]):
                    hits.append((i, i + n, canon))
                    for j in range(i, i + n):
                        taken[j] = True
        hits.sort()
        roles: dict[str, tuple[int, int]] = {}  # canonical -> (role rank, first position)
        for start, end, canon in hits:
            if _is_verb_use(words, start, end):
                continue
            role = _role(words, start)
            prev = roles.get(canon)
            if prev is None or (role, start) < prev:
                roles[canon] = (role, start)
        ordered = sorted(roles, key=lambda c: roles[c])
        if len(ordered) > limit:
            # keep the first destination (where things go) over a surplus direct object
            dest = [c for c in ordered if roles[c][0] == 2]
            if dest and dest[0] not in ordered[:limit]:
                ordered = ordered[: limit - 1] + [dest[0]]
        return ordered[:limit]


def _role(words: list[str], start: int) -> int:
    """0 tool, 1 direct object, 2 destination: from the preposition before the noun phrase.

    Walks back over articles and up to two other words (adjectives: "the small red ball") to the
    nearest preposition."""
    skipped = 0
    i = start - 1
    while i >= 0:
        w = words[i]
        if w in TOOL_PREPOSITIONS:
            return 0
        for p in _PLACE:
            if i - len(p) + 1 >= 0 and tuple(words[i - len(p) + 1 : i + 1]) == p:
                return 2
        if w in _ARTICLES:
            i -= 1
            continue
        if w in _STOP or skipped >= 2:
            return 1
        skipped += 1
        i -= 1
    return 1


_PLACE = sorted((tuple(p.split()) for p in PLACE_PREPOSITIONS), key=len, reverse=True)
_STOP = {"and", "then", "it", "them", "up", "down", "off", "out", "away", "back"}


def _is_verb_use(words: list[str], start: int, end: int) -> bool:
    """A one-word noun that opens a clause and is followed by an article is a verb ("brush the beans")."""
    if end - start != 1 or end >= len(words) or words[end] not in _ARTICLES:
        return False
    return start == 0 or words[start - 1] in _STOP or words[start - 1] in {"to", "please"}


def lexicon_names(instruction: str, extra: dict[str, list[str]] | None = None, limit: int = MAX_OBJECTS) -> list[str]:
    lex = Lexicon()
    if extra:
        lex = lex.extend(extra)
    return lex.find(instruction, limit)


# --- qwen-vl ------------------------------------------------------------------------------------------

QWEN_PROMPT = (
    "You see the first frame of a video in which a person's hand does this task: \"{instruction}\". "
    "List the physical objects the task involves, at most four, the object the hand grasps first. "
    "Answer with only a JSON list of short lower-case noun phrases, for example [\"spray bottle\", \"plant\"]."
)


def parse_name_list(text: str, limit: int = MAX_OBJECTS) -> list[str]:
    """Names from a model's answer: a JSON list if there is one (also inside ```json fences or with
    single quotes), else a list of quoted strings, else comma/newline separated items. Lower-cased,
    stripped of articles and punctuation, de-duplicated, at most `limit`."""
    raw: list[Any] | None = None
    for m in re.finditer(r"\[[^\[\]]*\]", text, flags=re.S):
        chunk = m.group(0)
        for attempt in (chunk, chunk.replace("'", '"')):
            try:
                val = json.loads(attempt)
            except json.JSONDecodeError:
                continue
            if isinstance(val, list):
                raw = val
                break
        if raw is not None:
            break
    if raw is None:
        quoted = re.findall(r"\"([^\"]{1,60})\"", text)
        if quoted:
            raw = quoted
    if raw is None:
        body = re.sub(r"```[a-z]*", "", text)
        body = body.split(":", 1)[-1]
        raw = [p for p in re.split(r"[,\n;]|\band\b", body) if p.strip()]
    names: list[str] = []
    for item in raw:
        if isinstance(item, dict):  # [{"name": "cup"}, ...]
            item = item.get("name") or item.get("object") or ""
        if not isinstance(item, str):
            continue
        words = [w for w in _words(item) if w not in _ARTICLES]
        words = [w for w in words if not w.isdigit()]
        if not words or len(words) > 4:
            continue
        name = " ".join(words)
        if name not in names:
            names.append(name)
    return names[:limit]


class QwenVLNamer:
    """Qwen3-VL from a local folder: `names(image, instruction)` -> list of names.

    The inputs are built from the folder's tokenizer, image processor and chat template (the tokenizer's,
    or `chat_template.jinja` / `chat_template.json` beside it), the way Qwen3VLProcessor builds them for
    one image: the image placeholder is repeated once per merged patch (grid t*h*w / merge_size^2). This
    avoids the processor class, which also constructs a video processor that needs torchvision."""

    def __init__(self, weights: str | Path, device: str | None = None, max_new_tokens: int = 48):
        from dppipe.vision.backends import load_pretrained

        self.weights = Path(weights)
        self.model, self.image_processor, self.device = load_pretrained(
            "qwen-vl", self.weights, model_class="Qwen3VLForConditionalGeneration",
            processor_class="AutoImageProcessor", device=device,
        )
        from transformers import AutoTokenizer

        self.folder = self.model.name_or_path and Path(self.model.name_or_path) or self.weights
        self.tokenizer = AutoTokenizer.from_pretrained(self.folder, local_files_only=True)
        self.template = self.tokenizer.chat_template or _read_chat_template(Path(self.folder))
        if not self.template:
            raise StageError(f"qwen-vl: {self.folder} has no chat template (tokenizer, chat_template.jinja or .json)")
        cfg = self.model.config
        self.image_token = self.tokenizer.convert_ids_to_tokens(cfg.image_token_id)
        self.max_new_tokens = max_new_tokens

    def inputs(self, image: np.ndarray, instruction: str) -> dict:
        import torch

        messages = [
            {
                "role": "user",
                "content": [
                    {"type": "image"},
                    {"type": "text", "text": QWEN_PROMPT.format(instruction=instruction)},
                ],
            }
        ]
        text = self.tokenizer.apply_chat_template(
            messages, chat_template=self.template, tokenize=False, add_generation_prompt=True
        )
        vis = self.image_processor(images=[image], return_tensors="pt")
        merge = int(getattr(self.image_processor, "merge_size", 2))
        n_tokens = int(vis["image_grid_thw"][0].prod()) // (merge * merge)
        if text.count(self.image_token) != 1:
            raise StageError(f"qwen-vl: the chat template gave {text.count(self.image_token)} image placeholders, not 1")
        text = text.replace(self.image_token, self.image_token * n_tokens)
        enc = self.tokenizer([text], return_tensors="pt")
        out = {
            "input_ids": enc["input_ids"],
            "attention_mask": enc["attention_mask"],
            "pixel_values": vis["pixel_values"].to(self.model.dtype),
            "image_grid_thw": vis["image_grid_thw"],
        }
        return {k: v.to(self.device) if isinstance(v, torch.Tensor) else v for k, v in out.items()}

    def answer(self, image: np.ndarray, instruction: str) -> str:
        import torch

        inputs = self.inputs(image, instruction)
        with torch.no_grad():
            out = self.model.generate(**inputs, max_new_tokens=self.max_new_tokens, do_sample=False)
        new_tokens = out[:, inputs["input_ids"].shape[1] :]
        return self.tokenizer.batch_decode(new_tokens, skip_special_tokens=True)[0]

    def names(self, image: np.ndarray, instruction: str, limit: int = MAX_OBJECTS) -> list[str]:
        text = self.answer(image, instruction)
        names = parse_name_list(text, limit)
        if not names:
            raise StageError(
                f"qwen-vl ({self.weights}) gave no object names for instruction {instruction!r}; it answered {text!r}"
            )
        return names


def _read_chat_template(folder: Path) -> str | None:
    jinja = folder / "chat_template.jinja"
    if jinja.is_file():
        return jinja.read_text()
    js = folder / "chat_template.json"
    if js.is_file():
        return json.loads(js.read_text()).get("chat_template")
    return None
