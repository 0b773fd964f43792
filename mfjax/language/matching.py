"""Open-vocabulary instruction matching: free text -> an ordered list of task ids.

`match_instruction(text, category=None)`:
1. splits the text into steps on sequencing words ("then", "after that", "and then",
   "next", "finally", commas, semicolons, "X before Y", "X after Y", "after X, Y",
   "before X, Y", a new verb after "and"), drops fillers ("first", "please", "could
   you", ...) and a "header:" before a list, moves a step marked "... first" to the
   front, merges "and <verb> it" back into its antecedent ("take the left sleeve and
   fold it in"), lets verbless fragments borrow the instruction's verb ("..., then the
   right one"), and expands "both sleeves" / "the sleeves" into the left and the right
   stage; a stage asked for twice is done once, where it first appears;
2. reads lexical cues: the garment words name the categories a text can be about
   (sleeve/arm -> short- or long-sleeve, leg/waistband -> pants, "T-shirt" -> short-sleeve,
   ...), the side words give the side a step folds from ("left sleeve", "from the left",
   "from left to right" -> left; a side that is only a destination, "over to the right",
   gives the other side), and a step without any side word is a bottom-up step;
3. embeds every step with the sentence encoder and scores it against the canonical
   descriptions and seen phrasings of each task (cosine, max over the task's phrasings);
   the cues restrict the candidates (hard constraints: embedding similarity alone often
   confuses left and right) and the embedding picks among what remains and decides
   whether the step is about folding at all (score >= `min_score`).

Anything that matches nothing well enough, or contradicts the garment (a sleeve of pants,
a leg of a T-shirt, a side fold of a no-sleeve top), raises `InstructionError` naming the
closest tasks; it never silently guesses.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from typing import Sequence

import numpy as np

from mfjax.language import instructions as ins
from mfjax.language.encoder import TextEncoder

# A step whose best allowed task scores below this is refused. The lowest-scoring unseen
# phrasing scores 0.40 and seen ones >= 0.89, but unrelated garment talk scores high too
# ("wash the shirt" 0.69): what refuses such text is the lexical folding cue (`_Step.
# folding`); this threshold is the second line.
MIN_SCORE = 0.35

_SLEEVED = frozenset({"short-sleeve", "long-sleeve"})
_TOPS = frozenset({"no-sleeve", "short-sleeve", "long-sleeve"})
_PANTS = frozenset({"pants"})

# word -> categories it is compatible with (intersected over a text)
_CATEGORY_WORDS: dict[str, frozenset[str]] = {}
for _w in ("no-sleeve", "sleeveless", "tank", "vest", "singlet", "camisole", "dress"):
    _CATEGORY_WORDS[_w] = frozenset({"no-sleeve"})
for _w in ("short-sleeve", "short-sleeved", "t-shirt", "tshirt", "tee", "polo"):
    _CATEGORY_WORDS[_w] = frozenset({"short-sleeve"})
for _w in ("long-sleeve", "long-sleeved", "sweater", "hoodie", "pullover", "jersey",
           "sweatshirt", "jacket", "coat", "cardigan"):
    _CATEGORY_WORDS[_w] = frozenset({"long-sleeve"})
for _w in ("pants", "trousers", "trouser", "jeans", "slacks", "chinos", "joggers",
           "leggings", "shorts", "leg", "legs", "waistband", "crotch", "ankle", "ankles"):
    _CATEGORY_WORDS[_w] = _PANTS
for _w in ("sleeve", "sleeves", "arm", "arms"):
    _CATEGORY_WORDS[_w] = _SLEEVED
for _w in ("shirt", "blouse", "collar", "neckline", "neck", "shoulder", "shoulders",
           "chest", "armpit", "armpits"):
    _CATEGORY_WORDS[_w] = _TOPS
_CATEGORY_BIGRAMS = {("short", "sleeve"): "short-sleeve", ("short", "sleeves"): "short-sleeve",
                     ("short", "sleeved"): "short-sleeve", ("long", "sleeve"): "long-sleeve",
                     ("long", "sleeves"): "long-sleeve", ("long", "sleeved"): "long-sleeve",
                     ("no", "sleeve"): "no-sleeve", ("no", "sleeves"): "no-sleeve"}

_FOLD_VERBS = frozenset("""fold folds folding folded tuck tucks tucking tucked double
doubling doubled""".split())
_MOVE_VERBS = frozenset("""bring bringing lift lifting take taking move moving flip flipping
cross crossing put putting lay laying place placing stack stacking swing swinging raise
raising start starting begin beginning roll rolling turn turning pull pulling drag dragging
push pushing grab grabbing pick picking go goes going finish finishing""".split())
_VERBS = _FOLD_VERBS | _MOVE_VERBS
_DIRECTION_WORDS = frozenset("""up upward upwards bottom-up in inward inwards over across onto
into toward towards half middle centre center down under together lengthwise sideways from
meet meets""".split())
_SIDE_WORDS = frozenset({"left", "right", "left-hand", "right-hand"})
_CONTINUATION_WORDS = frozenset({"other", "one", "both", "up"})
_PART_WORDS = frozenset(set(_CATEGORY_WORDS) | {"hem", "hems", "bottom", "cuff", "cuffs",
                                                 "garment", "cloth", "clothes", "waist",
                                                 "hemline", "opening", "openings"})
_DEST_MARKERS = frozenset({"to", "towards", "toward", "onto", "into", "over", "across",
                           "meet", "meets"})
_NOT_SIDE_AFTER = frozenset({"now", "away", "here", "there", "after", "before", "then"})
_POLITE_RE = re.compile(r"\b(?:go ahead and|could you please|could you|can you please|can you|"
                        r"would you please|would you|i'd like you to|i would like you to|"
                        r"i want you to|kindly|please)\b\s*", flags=re.I)
_FILLER_START = ("after that", "after this", "afterwards", "afterward", "finally", "next",
                 "subsequently", "followed by", "and then", "first of all", "to begin with", "to begin", "to start", "to finish",
                 "first", "firstly", "second", "secondly", "third", "thirdly", "lastly",
                 "last", "please", "and", "also", "now", "so", "ok", "okay", "then")
_FILLER_END = ("first", "last", "at the end", "afterwards", "please", "next", "too")

_WORD_RE = re.compile(r"[a-z0-9]+(?:-[a-z0-9]+)*")
_VERB_ALT = "|".join(sorted(_VERBS, key=len, reverse=True))
_PRONOUN_CLAUSE_RE = re.compile(rf"(?:{_VERB_ALT})\s+(?:it|them)\b", flags=re.I)
_SEPARATOR_RE = re.compile(
    r"\s*(?:[,;:!?]+|\.(?:\s|$)|\.$)\s*(?:and\s+then\b|and\s+finally\b|and\b)?"
    r"|\s+\band\s+then\b|\s+\bafter\s+(?:that|this|which)\b|\s+\bafterwards?\b"
    r"|\s+\bthen\b|\s+\band\s+finally\b|\s+\bfinally\b"
    r"|\s+\bsubsequently\b|\s+\bfollowed\s+by\b"
    rf"|\s+\band\b(?=\s+(?:{_VERB_ALT}|the\s+(?:left|right|other)|left|right|also)\b)"
    rf"|\s+\bnext\b(?=\s*,|\s+(?:{_VERB_ALT}|the\s+(?:left|right|other|hem)|left|right)\b)")


class InstructionError(ValueError):
    """An instruction that matches no task well enough or contradicts the garment.

    Attributes: `closest`: [(task_id, score)] the nearest tasks, best first.
    """

    def __init__(self, message: str, closest: Sequence[tuple[str, float]] = ()):
        self.closest = list(closest)
        if self.closest:
            message += "; closest tasks: " + ", ".join(f"{t} ({s:.2f})"
                                                       for t, s in self.closest)
        super().__init__(message)


@dataclasses.dataclass(frozen=True)
class MatchResult:
    """task_ids: the stages asked for, in order; scores: the cosine similarity of each
    step's text to its task's phrasings; category: the garment category; category_source:
    'given', 'text' (named by the instruction's words) or 'similarity' (the best-scoring
    category among those the words allow); clauses: the step texts."""

    task_ids: list[str]
    scores: list[float]
    category: str
    category_source: str
    clauses: list[str]

    def to_json(self) -> dict:
        return {"task_ids": list(self.task_ids),
                "scores": [round(float(s), 4) for s in self.scores],
                "category": self.category, "category_source": self.category_source,
                "clauses": list(self.clauses)}


def _words(text: str) -> list[str]:
    return _WORD_RE.findall(text.lower().replace("\u2019", "'"))


def _strip_fillers(clause: str) -> str:
    c = clause.strip(" .,;:!?").strip()
    changed = True
    while changed and c:
        changed = False
        low = c.lower()
        for f in _FILLER_START:
            if low == f or low.startswith(f + " "):
                c = c[len(f):].strip(" ,")
                changed = True
                break
        low = c.lower()
        for f in _FILLER_END:
            if low == f or low.endswith(" " + f):
                c = c[:len(c) - len(f)].strip(" ,")
                changed = True
                break
    return c


def _split_before_after(clause: str) -> list[str]:
    """'X before Y' -> [X, Y]; 'X after Y' -> [Y, X] (not 'after that')."""
    m = re.search(r"\s+\b(before|after)\b\s+(?!that\b|this\b|which\b|wards?\b)", clause,
                  flags=re.I)
    if m is None or m.start() == 0:
        return [clause]
    x, y = clause[:m.start()], clause[m.end():]
    if not _words(x) or not _words(y):
        return [clause]
    return [x, y] if m.group(1).lower() == "before" else [y, x]


def split_steps(text: str) -> list[str]:
    """Splits an instruction into step texts, in the order they are to be done."""
    text = _POLITE_RE.sub("", text.replace("\u2019", "'"))
    pieces, seps, pos = [], [], 0  # seps[i]: the separator before pieces[i]
    prev = None  # the last separator seen
    for m in _SEPARATOR_RE.finditer(text):
        pieces.append(text[pos:m.start()])
        seps.append(None if pos == 0 else prev)
        prev, pos = m.group(0).strip().lower(), m.end()
    pieces.append(text[pos:])
    seps.append(None if pos == 0 else prev)
    steps: list[str] = []
    first: list[bool] = []  # 'left one first': moved to the front
    pending_before: list[str] = []  # 'before X, Y' -> Y then X
    for k, (piece, sep) in enumerate(zip(pieces, seps)):
        nxt = seps[k + 1] if k + 1 < len(seps) else None
        if nxt is not None and nxt.startswith(":") and not set(_words(piece)) & _SIDE_WORDS:
            continue  # 'Fold the shirt: left sleeve, right sleeve, ...' - a header
        marked = bool(re.search(r"\bfirst\s*$", piece.strip(" .,;:!?"), flags=re.I))
        piece = _strip_fillers(piece)
        lead = re.match(r"(before|after)\s+", piece, flags=re.I)
        if lead and lead.group(1).lower() == "before":
            pending_before.append(_strip_fillers(piece[lead.end():]))
            continue
        if lead:
            piece = piece[lead.end():]
        for sub in _split_before_after(piece):
            sub = _strip_fillers(sub)
            if not _words(sub):
                continue
            # 'take the left sleeve and fold it in': '<verb> it/them' joined by a bare
            # 'and' continues its antecedent's step.
            if steps and sep == "and" and _PRONOUN_CLAUSE_RE.match(sub):
                steps[-1] = steps[-1] + " and " + sub
                continue
            steps.append(sub)
            first.append(marked)
        if pending_before and steps:
            steps.extend(pending_before)
            first.extend([False] * len(pending_before))
            pending_before = []
    for p in pending_before:
        if _words(p):
            steps.append(p)
            first.append(False)
    return [s for s, f in zip(steps, first) if f] + [s for s, f in zip(steps, first) if not f]


def _side_of(words: list[str]) -> str | None:
    """The side a step folds from: 'left' / 'right' / None (no side word)."""
    sides = []
    for i, w in enumerate(words):
        w = {"left-hand": "left", "right-hand": "right"}.get(w, w)
        if w not in ("left", "right"):
            continue
        nxt = words[i + 1] if i + 1 < len(words) else ""
        prv = words[i - 1] if i >= 1 else ""
        if w == "right" and (nxt in _NOT_SIDE_AFTER or prv == "all"):
            continue
        before = [x for x in words[max(0, i - 3):i] if x not in ("the", "its", "her", "his")]
        role = "dest" if before and before[-1] in _DEST_MARKERS else "src"
        if before and before[-1] == "from":
            role = "from"
        sides.append((w, role))
    if not sides:
        return None
    for want in ("from", "src"):
        for w, role in sides:
            if role == want:
                return w
    return {"left": "right", "right": "left"}[sides[0][0]]


def _text_categories(words: list[str]) -> tuple[frozenset[str], list[str]]:
    """Categories the words allow (intersection) and the words that constrained them."""
    allowed = frozenset(ins.CATEGORIES)
    cues = []
    for i, w in enumerate(words):
        cats = None
        if i + 1 < len(words) and (w, words[i + 1]) in _CATEGORY_BIGRAMS:
            cats = frozenset({_CATEGORY_BIGRAMS[(w, words[i + 1])]})
            cue = f"{w} {words[i + 1]}"
        elif w in _CATEGORY_WORDS and not (i >= 1 and (words[i - 1], w) in _CATEGORY_BIGRAMS):
            cats = _CATEGORY_WORDS[w]
            cue = w
        if cats is not None:
            new = allowed & cats
            cues.append(cue)
            if not new:
                return frozenset(), cues
            allowed = new
    return allowed, cues


@dataclasses.dataclass(frozen=True)
class _Step:
    text: str            # the step text as written
    query: str           # what is embedded ("fold ..." added to a verbless fragment)
    side: str | None     # 'left' / 'right' / None -> bottom-up
    both: bool           # 'both sleeves' / 'the sleeves': a left and a right stage
    folding: bool        # lexical cue that the step is about folding a garment


def _analyse(step_texts: list[str], text: str) -> list[_Step]:
    out, prev_side = [], None
    # A verbless fragment ('the right one') borrows the verb of the instruction ('fold
    # the left sleeve, then the right one'); a list of parts without any verb ('left
    # sleeve, right sleeve, then the hem') must start with a part and a side/direction.
    w0 = set(_words(step_texts[0])) if step_texts else set()
    has_verb = bool(set(_words(text)) & _VERBS) or bool(
        w0 & _PART_WORDS and w0 & (_SIDE_WORDS | _DIRECTION_WORDS))
    for t in step_texts:
        words = _words(t)
        side = _side_of(words)
        if side is None and "other" in words and prev_side is not None:
            side = {"left": "right", "right": "left"}[prev_side]
        ws = set(words)
        both = side is None and bool(
            ws & {"sleeves", "arms"} or ("both" in ws and ws & {"sides", "sleeves", "arms"}))
        has_side = bool(ws & _SIDE_WORDS)
        part, direction = bool(ws & _PART_WORDS), bool(ws & _DIRECTION_WORDS)
        if ws & _VERBS:
            # 'fold'/'tuck' + (part | direction | side), or a movement verb + part +
            # (direction | side): 'bring the hem up', not 'put on your sweater'.
            query = t
            folding = ((bool(ws & _FOLD_VERBS) and (part or direction or has_side))
                       or (part and (direction or has_side)))
        else:
            query = "fold " + t if has_verb else t
            folding = (part or has_side or direction or bool(ws & _CONTINUATION_WORDS)
                       ) if has_verb else (part and (has_side or direction))
        out.append(_Step(t, query, side, both, folding))
        prev_side = side if side is not None else ("right" if both else prev_side)
    return out


class _Bank:
    """Unit embeddings of each task's canonical description + seen phrasings."""

    def __init__(self, encoder: TextEncoder):
        texts, owner = [], []
        for t in ins.TASK_IDS:
            for p in dict.fromkeys(s.lower() for s in ins.all_phrasings(t, "seen")):
                texts.append(p)
                owner.append(t)
        emb = np.asarray(encoder.encode(texts), np.float32)
        self.emb = emb / np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
        self.owner = np.array([ins.TASK_IDS.index(t) for t in owner])

    def scores(self, queries: np.ndarray) -> np.ndarray:
        """queries: [Q, D] unit rows -> [Q, num_tasks] max cosine over each task's bank."""
        q = queries / np.maximum(np.linalg.norm(queries, axis=1, keepdims=True), 1e-12)
        sim = q @ self.emb.T
        out = np.full((q.shape[0], len(ins.TASK_IDS)), -1.0, np.float32)
        for k in range(len(ins.TASK_IDS)):
            out[:, k] = sim[:, self.owner == k].max(axis=1)
        return out


_BANKS: dict[int, tuple[TextEncoder, _Bank]] = {}


def _bank_for(encoder: TextEncoder) -> _Bank:
    hit = _BANKS.get(id(encoder))
    if hit is None or hit[0] is not encoder:
        hit = (encoder, _Bank(encoder))
        _BANKS[id(encoder)] = hit
    return hit[1]


@functools.lru_cache(maxsize=1)
def _default_cached_encoder():
    from mfjax.language.cache import CachedEncoder
    from mfjax.language.encoder import default_encoder
    return CachedEncoder(default_encoder())


def _closest(row: np.ndarray, allowed: Sequence[str] | None = None, k: int = 3):
    order = np.argsort(-row)
    out = [(ins.TASK_IDS[i], float(row[i])) for i in order
           if allowed is None or ins.TASK_IDS[i] in allowed]
    return out[:k]


def _candidates(step: _Step, category: str) -> list[str]:
    methods = [step.side] if step.side else (["left", "right"] if step.both else ["bottom-up"])
    return [f"{category}/{m}" for m in methods if f"{category}/{m}" in ins.TASK_IDS]


def match_instruction(text: str, category: str | None = None,
                      encoder: TextEncoder | None = None,
                      min_score: float = MIN_SCORE) -> MatchResult:
    """Maps a free-text folding instruction onto task ids, in the order asked.

    Args:
      text: e.g. "fold the left sleeve, then the right one, then bring the hem up".
      category: the observed garment's category (restricts the candidates); None lets
        the instruction's words, then embedding similarity, decide.
      encoder: a `TextEncoder`; default the MiniLM encoder behind the on-disk cache.
      min_score: the least cosine similarity a step must reach.
    Returns: `MatchResult` (task_ids, scores, category, category_source, clauses).
    Raises: `InstructionError` (a ValueError) when a step matches no task well enough
      or the instruction contradicts the garment; ValueError for a bad argument.
    """
    if not isinstance(text, str):
        raise ValueError(f"instruction must be a str, got {type(text).__name__}")
    if category is not None:
        ins._check_category(category)
    if not _words(text):
        raise InstructionError(f"empty instruction {text!r}")
    encoder = encoder if encoder is not None else _default_cached_encoder()
    bank = _bank_for(encoder)
    steps = _analyse(split_steps(text), text) or [_Step(text, text, None, False, False)]
    scores = bank.scores(np.asarray(encoder.encode([s.query for s in steps]), np.float32))

    allowed, cues = _text_categories(_words(text))
    if not allowed:
        raise InstructionError(
            f"instruction {text!r} names parts of different garments ({', '.join(cues)})",
            _closest(scores.max(axis=0)))
    if category is not None and category not in allowed:
        raise InstructionError(
            f"instruction {text!r} contradicts the garment: a {category} garment has no "
            f"{' / '.join(c for c in cues if category not in _cats_of(c))}",
            _closest(scores.max(axis=0)))

    def plan(cat: str):
        tids, sc = [], []
        for i, st in enumerate(steps):
            cands = _candidates(st, cat)
            if not cands:
                return None, i
            for c in cands:
                tids.append(c)
                sc.append(float(scores[i, ins.TASK_IDS.index(c)]))
        return (tids, sc), None

    if category is not None:
        cats, source = [category], "given"
    elif len(allowed) == 1:
        cats, source = [next(iter(allowed))], "text"
    else:
        cats, source = [c for c in ins.CATEGORIES if c in allowed], "similarity"
    best, failed = None, None
    for cat in cats:
        p, bad = plan(cat)
        if p is None:
            failed = failed or (cat, bad)
            continue
        if best is None or np.mean(p[1]) > np.mean(best[1][1]):
            best = (cat, p)
    if best is None:
        cat, i = failed
        st = steps[i]
        what = f"a fold from the {st.side}" if st.side else "this fold"
        raise InstructionError(
            f"step {st.text!r} asks for {what}, which a {cat} garment does not have "
            f"(its stages: {', '.join(ins.task_ids(cat))})", _closest(scores[i]))
    cat, (tids, sc) = best
    steps_of = [i for i, st in enumerate(steps) for _ in _candidates(st, cat)]
    # Each step must look like a folding instruction for its task.
    k = 0
    for i, st in enumerate(steps):
        n = len(_candidates(st, cat))
        if not st.folding:
            raise InstructionError(
                f"step {st.text!r} is not a garment-folding instruction (it needs a "
                f"folding verb with a garment part, a side or a direction)",
                _closest(scores[i]))
        if min(sc[k:k + n]) < min_score:
            raise InstructionError(
                f"step {st.text!r} does not match any folding task well enough "
                f"(best allowed score {max(sc[k:k + n]):.2f} < {min_score:.2f})",
                _closest(scores[i]))
        k += n
    # A stage asked for twice ('take the right sleeve, fold it over to the left') is done
    # once, where it first appears.
    keep = [j for j, t in enumerate(tids) if t not in tids[:j]]
    return MatchResult([tids[j] for j in keep], [sc[j] for j in keep], cat, source,
                       [steps[steps_of[j]].text for j in keep])


def _cats_of(cue: str) -> frozenset[str]:
    w = tuple(cue.split())
    if len(w) == 2:
        return frozenset({_CATEGORY_BIGRAMS[w]})
    return _CATEGORY_WORDS[w[0]]


def complete_plan(task_ids: Sequence[str], category: str) -> list[str]:
    """Appends the category's remaining default stages, in default order.

    `complete_plan(["long-sleeve/right"], "long-sleeve")` ->
    ["long-sleeve/right", "long-sleeve/left", "long-sleeve/bottom-up"].
    """
    ins._check_category(category)
    for t in task_ids:
        if ins.task_category(t) != category:
            raise ValueError(f"task {t!r} is not a {category} task")
    rest = [t for t in ins.stages_for(category) if t not in task_ids]
    return list(task_ids) + rest
