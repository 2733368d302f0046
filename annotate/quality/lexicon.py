"""Reading a strategy: what it says about the four command categories and which objects it names.

Two documented lexicons, applied clause by clause with the same negation and hedging rules:

- :data:`COMMAND_CUES`: phrases that commit the driver to a command ("turn left at the
  intersection", "change to the right lane", "slow down", "come to a stop", "speed up", "brake
  hard"). A cue *asserted* in a clause restricts its category to the options it allows; a
  *negated* cue ("no need to brake", "do not change lanes") excludes options; a *hedged* cue
  ("prepare to turn left", "be ready to stop", "if the light turns red, stop") says nothing.
- :data:`OBJECT_WORDS`: words that name traffic participants and road objects, mapped onto the
  nuScenes detection classes (``car``, ``truck``, ``bus``, ``trailer``, ``construction_vehicle``,
  ``pedestrian``, ``motorcycle``, ``bicycle``, ``traffic_cone``, ``barrier``); "vehicle" names the
  vehicle group (any of the first six or motorcycle). Negated mentions ("no pedestrians", "no
  traffic participants") and hedged ones ("watch for pedestrians who may cross") name nothing.

How a strategy is read (:func:`read_strategy`):

1. The paper's template opening ("When driving in the current scenario, the driving
   decision-making thinking process is:") is removed, the text lower-cased.
2. Sentences split at ``. ; ! ?``; a sentence that opens with a condition (:data:`CONDITIONS`:
   "if", "in case", "unless", "should", "once", "as soon as", "after", "in the event") is hedged as
   a whole: its commands are what the driver would do *if*.
3. Clauses split at commas and at the connectives "so", "and", "but", "then", "while", "because",
   "otherwise".
4. In a clause, a cue is **hedged** when a hedge word (:data:`HEDGES`: "prepare to", "be ready
   to", "may", "might", "could", "watch for", "consider", ...) stands anywhere before it in the
   clause, **negated** when a negator (:data:`NEGATORS`: "not", "n't", "no", "never", "without",
   "avoid", "instead of", "rather than", "no need to", ...) stands within :data:`NEGATION_WINDOW`
   words before it, and ignored when it describes another road user (:data:`THIRD_PARTY`: "the car
   ahead is turning left" is not the ego's turn).

The lexicon was written against the hand-labelled dev sentences of
``tests/fixtures/quality_sentences.py`` and checked on its held-out ones
(``tests/annotate/test_quality_lexicon.py``; both figures are in ``docs/quality.md``); it reads English only and knows nothing of the image. What it cannot read it
leaves unread: a category with no cue is never a contradiction.
"""
from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass, field

from schemas import CATEGORIES, OPTIONS

#: The paper's template opening, removed before reading (case-insensitive, up to its colon).
OPENING_RE = re.compile(r"^\s*when driving in the current scenario\b[^:：]*[:：]", re.IGNORECASE)

_ALL = {cat: frozenset(OPTIONS[cat]) for cat in CATEGORIES}


@dataclass(frozen=True)
class Cue:
    """One phrase family. ``allows``: per category, the options a clause asserting it permits;
    ``denies``: per category, the options a clause negating it excludes."""

    name: str
    pattern: str
    allows: dict[str, frozenset[str]]
    denies: dict[str, frozenset[str]]
    regex: re.Pattern = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "regex", re.compile(self.pattern))


def _cue(name: str, pattern: str, allows: dict[str, Iterable[str]], denies: dict[str, Iterable[str]]) -> Cue:
    return Cue(name, pattern, {c: frozenset(v) for c, v in allows.items()}, {c: frozenset(v) for c, v in denies.items()})


_SIDE = {"left": ("LEFT_TURN", "CHANGE_LANE_LEFT"), "right": ("RIGHT_TURN", "CHANGE_LANE_RIGHT")}


def _direction_cues(side: str) -> list[Cue]:
    turn, change = _SIDE[side]
    return [
        _cue(f"turn {side}",
             rf"\b(?:turn(?:s|ing|ed)?|steer(?:s|ing)?|bear(?:s|ing)?|veer(?:s|ing)?|head(?:s|ing)?|swing(?:s|ing)?)"
             rf"(?: (?:to|toward|towards) the)? {side}\b(?! lane)"
             rf"|\b(?:make|makes|making|take|takes|taking|do|doing|perform|performing|complete|completing|execute)"
             rf" (?:a|the|this) (?:\w+ )?{side}(?:[- ]?turn)?\b(?! lane)"
             rf"|\b{side}[- ]?turn(?!s? lane|[- ]only)\b",
             {"direction": [turn]}, {"direction": [turn]}),
        _cue(f"change lane {side}",
             rf"\b(?:chang|switch|mov|merg|shift|mov)(?:e|es|ed|ing)?(?: over)?(?: lanes?)?(?: (?:in)?to| towards?)"
             rf" the {side}(?:[- ]hand)?(?: adjacent| neighbouring| neighboring| free| open| next)? lane\b"
             rf"|\bchang(?:e|es|ed|ing) lanes? (?:to the |towards the )?{side}\b"
             rf"|\b{side}(?:ward)? lane change\b|\blane change (?:to|towards) the {side}\b"
             rf"|\b(?:overtak|pass)(?:e|es|ed|ing)? (?:\w+ ){{0,3}}(?:on|via) the {side}\b",
             {"lane": [change]}, {"lane": [change]}),
    ]


COMMAND_CUES: tuple[Cue, ...] = (
    *_direction_cues("left"),
    *_direction_cues("right"),
    _cue("go straight",
         r"\b(?:go|goes|going|continue|continues|continuing|proceed|proceeds|proceeding|drive|drives|driving|keep|"
         r"keeps|keeping|head|heads|heading|move|moves|moving|travel|travels|travelling|traveling|carry on|stay) "
         r"(?:\w+ )?straight\b(?! road| section| stretch| lane)|\bstraight through\b",
         {"direction": ["CONTINUE_STRAIGHT"]}, {"direction": ["CONTINUE_STRAIGHT"]}),
    _cue("change lanes",
         r"\b(?:chang|switch)(?:e|es|ed|ing) (?:lanes?|to another lane|to a different lane)\b(?! (?:to|towards) the)"
         r"|\blane changes?\b(?! (?:to|towards) the)",
         {"lane": ["CHANGE_LANE_LEFT", "CHANGE_LANE_RIGHT"]}, {"lane": ["CHANGE_LANE_LEFT", "CHANGE_LANE_RIGHT"]}),
    _cue("keep lane",
         r"\b(?:keep|keeps|keeping|stay|stays|staying|remain|remains|remaining|maintain|maintains|maintaining|hold|"
         r"holds|holding|follow|follows|following)(?: (?:centred|centered|centrally|to|within|inside|in)){0,2}"
         r" (?:the |its |our |my |your |this |current |same |present |ego |own )*lane\b(?! change| marking)",
         {"lane": ["KEEP_LANE"]}, {"lane": ["KEEP_LANE"]}),
    _cue("emergency brake",
         r"\bemergency[- ]brak\w*|\bemergency stop\b|\bhard[- ]brak\w*|\bfull brak\w*|\bslam\w* on the brakes?\b"
         r"|\bbrak(?:e|es|ing) (?:hard|sharply|firmly|heavily|suddenly|abruptly|immediately|at once|now|urgently)\b"
         r"|\bapply(?:ing)? (?:the |full )?brakes? (?:hard|firmly|immediately|at once|now)\b"
         r"|\bstop(?:s|ping)? (?:immediately|at once|abruptly|suddenly|now)\b",
         {"emergency": ["EMERGENCY_BRAKE"], "speed": ["DECELERATE"]}, {"emergency": ["EMERGENCY_BRAKE"]}),
    _cue("stop",
         r"\b(?:come|comes|coming|came|bring|brings|bringing)(?: \w+){0,3} to a (?:complete |full |gentle |smooth )?"
         r"(?:stop|standstill|halt)\b"
         r"|(?<!bus )\b(?:stop|stops|stopping|halt|halts|halting)\b(?![ -](?:line|lines|sign|signs|bar|-and-go|and go))"
         r"|\bremain(?:s|ing)? (?:stopped|stationary)\b|\bwait(?:s|ing)? (?:at|behind) the (?:stop )?line\b",
         {"emergency": ["PARK", "EMERGENCY_BRAKE"], "speed": ["DECELERATE", "MAINTAIN_SPEED"]},
         {"emergency": ["PARK"]}),
    _cue("park",
         r"\b(?:park|parks|pull over|pulls over|pulling over)\b(?! (?:lot|area|space|bay))",
         {"emergency": ["PARK"]}, {"emergency": ["PARK"]}),
    _cue("slow down",
         r"\bslow(?:s|ing|ed)? down\b|\bslow(?:s|ing)? (?:the (?:vehicle|car) )?down\b|\bdecelerat\w*"
         r"|\b(?:reduc|lower)(?:e|es|ed|ing) (?:the |its |our |your |my )?(?:current )?speed\b"
         r"|\bease(?:s|d)? off\b",
         {"speed": ["DECELERATE"]}, {"speed": ["DECELERATE"]}),
    _cue("brake",
         r"\bbrak(?:e|es|ed|ing)\b(?! lights?)|\bapply(?:ing)? (?:the )?brakes?\b",
         {"speed": ["DECELERATE"]}, {"speed": ["DECELERATE"], "emergency": ["EMERGENCY_BRAKE"]}),
    _cue("speed up",
         r"\baccelerat(?:e|es|ed|ing|ion)\b|\bspeed(?:s|ing)? up\b"
         r"|\b(?:increas|rais)(?:e|es|ed|ing) (?:the |its |our |your |my )?(?:current )?speed\b"
         r"|\b(?:pick|picks|picking) up (?:the )?speed\b|\bgain(?:s|ing)? speed\b|\b(?:go|drive) faster\b",
         {"speed": ["ACCELERATE"]}, {"speed": ["ACCELERATE"]}),
    _cue("maintain speed",
         r"\b(?:maintain|maintains|maintaining|keep|keeps|keeping|hold|holds|holding)"
         r" (?:the |a |its |our |your |my |current |present |constant |steady |same |safe |cruising )*speed\b"
         r"|\b(?:steady|constant|unchanged) (?:speed|pace)\b|\bcruis(?:e|es|ing)\b",
         {"speed": ["MAINTAIN_SPEED"]}, {"speed": ["MAINTAIN_SPEED"]}),
)

#: Hedges: a cue after one of these in its clause is not a commitment.
HEDGES: tuple[str, ...] = (
    "prepare to", "prepares to", "preparing to", "prepare for", "preparing for", "be prepared to", "ready to",
    "ready for", "may", "might", "could", "would", "possibly", "perhaps", "potentially", "watch for", "watch out for",
    "look out for", "be alert", "be aware", "be cautious", "consider", "considering", "plan to", "planning to",
    "intend to", "expect to", "will need to", "in order to later", "if needed", "if necessary", "when needed",
    "when necessary", "later", "eventually", "upcoming", "in anticipation",
)
#: Conditions: a sentence that opens with one of these is hedged as a whole.
CONDITIONS: tuple[str, ...] = ("if", "in case", "unless", "should", "once", "as soon as", "after", "in the event",
                               "when the light turns", "when the signal turns", "when it turns")
#: Negators: a cue within NEGATION_WINDOW words after one of these is negated.
NEGATORS: tuple[str, ...] = (
    "not", "n't", "no", "never", "without", "avoid", "avoids", "avoiding", "instead of", "rather than",
    "no need to", "unnecessary to", "refrain from", "nor", "neither", "none",
)
NEGATION_WINDOW = 5
#: Another road user as the subject right before a cue: its manoeuvre, not the ego's.
THIRD_PARTY = re.compile(
    r"\b(?:car|cars|vehicle|vehicles|truck|trucks|bus|buses|cyclist|cyclists|pedestrian|pedestrians|traffic|driver|"
    r"drivers|motorcycle|motorcyclist|bike|someone|other|others|it|they|road|street|lane|route|path|curve|bend)"
    r"(?:(?: \w+){0,3} (?:is|are|was|were|will be|has been|have been|appears to be|seems to be)(?: \w+)?"
    r"|(?: (?:in front|ahead|behind|nearby|in front of us|on the (?:left|right)|in the (?:\w+ )?lane))?) $")
_EGO = re.compile(r"\b(?:ego|we|i|you|our car|my car)\b")

_SENTENCE_RE = re.compile(r"[.;!?]+(?:\s+|$)")
_CLAUSE_RE = re.compile(r",|\s+(?:so|and|but|then|while|because|otherwise|whereas)\s+")
_WORD_RE = re.compile(r"[a-z']+")


def _phrase_re(words: Iterable[str], end: str = r"\b") -> re.Pattern:
    alts = sorted((re.escape(w).replace(r"\ ", r"\s+") for w in words), key=len, reverse=True)
    return re.compile(r"(?:^|\b|(?<=\w))(?:" + "|".join(alts) + ")" + end)


_HEDGE_RE = _phrase_re(HEDGES)
_CONDITION_RE = re.compile(r"^\s*(?:" + "|".join(re.escape(c) for c in sorted(CONDITIONS, key=len, reverse=True)) + r")\b")
_NEGATOR_RE = re.compile(r"(?:\b(?:" + "|".join(re.escape(n) for n in NEGATORS if n != "n't") + r")\b|n't\b)")


def body(text: str | None) -> str:
    """The strategy without the template opening, lower-cased, whitespace collapsed."""
    if not text:
        return ""
    return " ".join(OPENING_RE.sub("", text, count=1).lower().split())


def clauses(text: str) -> Iterable[tuple[str, bool]]:
    """(clause, hedged by a sentence-opening condition) of a lower-cased body, in order."""
    for sentence in _SENTENCE_RE.split(text):
        sentence = sentence.strip()
        if not sentence:
            continue
        conditional = bool(_CONDITION_RE.match(sentence))
        for clause in _CLAUSE_RE.split(sentence):
            if clause.strip():
                yield clause.strip(), conditional


def _mode(clause: str, start: int, conditional: bool) -> str:
    """How the cue starting at ``start`` of ``clause`` stands: asserted, negated, hedged or other (third party)."""
    before = clause[:start]
    if conditional or _HEDGE_RE.search(before):
        return "hedged"
    if THIRD_PARTY.search(before) and not _EGO.search(before):
        return "other"
    window = " ".join(_WORD_RE.findall(before)[-NEGATION_WINDOW:])
    if window and _NEGATOR_RE.search(window):
        return "negated"
    return "asserted"


@dataclass
class Reading:
    """What one strategy says per category: ``allowed`` (asserted cues' options, intersected;
    None: no assertion), ``excluded`` (negated cues' options), the cues seen with their mode, and
    the object classes it names (:func:`read_objects`)."""

    allowed: dict[str, frozenset[str]] = field(default_factory=dict)
    excluded: dict[str, frozenset[str]] = field(default_factory=dict)
    cues: list[tuple[str, str]] = field(default_factory=list)  # (cue name, mode)
    mixed: set[str] = field(default_factory=set)  # categories whose assertions disagree with each other

    def verdicts(self) -> dict[str, tuple[str, frozenset[str]]]:
        """Per category the lexicon's verdict: ("allows", options) or ("excludes", options); a mixed
        category (assertions that disagree) gives none."""
        out: dict[str, tuple[str, frozenset[str]]] = {}
        for cat in CATEGORIES:
            if cat in self.mixed:
                continue
            if cat in self.allowed:
                out[cat] = ("allows", self.allowed[cat] - self.excluded.get(cat, frozenset()))
            elif cat in self.excluded:
                out[cat] = ("excludes", self.excluded[cat])
        return out

    def contradicts(self, category: str, option: str | None) -> bool:
        """Whether ``option`` (a command of the frame) contradicts what the strategy says of ``category``."""
        if option is None or category in self.mixed:
            return False
        if option in self.excluded.get(category, frozenset()):
            return True
        allowed = self.allowed.get(category)
        return allowed is not None and option not in allowed


def _clause_events(clause: str, conditional: bool) -> tuple[tuple[int, str], ...]:
    """The cues of one clause, in reading order: (index into :data:`COMMAND_CUES`, mode). A clause reads the
    same wherever it stands (nothing carries over from one clause to the next), which is what lets
    :func:`read_commands_many` read each distinct clause once."""
    taken: list[tuple[int, int]] = []
    out: list[tuple[int, str]] = []
    for i, cue in enumerate(COMMAND_CUES):
        for m in cue.regex.finditer(clause):
            if any(a < m.end() and m.start() < b for a, b in taken):
                continue  # a longer cue already read these words ("brake hard" is not also "brake")
            taken.append((m.start(), m.end()))
            out.append((i, _mode(clause, m.start(), conditional)))
    return tuple(out)


def _fold(events: Iterable[tuple[int, str]]) -> Reading:
    """The reading of a strategy from its clauses' cues, in order."""
    r = Reading()
    for i, mode in events:
        cue = COMMAND_CUES[i]
        r.cues.append((cue.name, mode))
        if mode == "asserted":
            for cat, opts in cue.allows.items():
                prev = r.allowed.get(cat)
                both = opts if prev is None else prev & opts
                if not both:
                    r.mixed.add(cat)
                r.allowed[cat] = both or (prev if prev is not None else opts)
        elif mode == "negated":
            for cat, opts in cue.denies.items():
                r.excluded[cat] = r.excluded.get(cat, frozenset()) | opts
    return r


def read_commands(text: str | None) -> Reading:
    """What ``text`` (a strategy) commits the driver to, per category (see the module docstring)."""
    return _fold(e for clause, conditional in clauses(body(text)) for e in _clause_events(clause, conditional))


#: Cue words: a clause none of whose words starts one of these has no cue (every alternative of every
#: cue pattern starts with one, checked by tests/annotate/test_quality_lexicon_fast.py), so its cues
#: need not be looked for.
_CUE_START_RE = re.compile(
    r"\b(?:turn|steer|bear|veer|head|swing|make|making|take|taking|do|doing|perform|complet|execut|left|right|"
    r"chang|switch|mov|merg|shift|overtak|pass|lane|go|goes|going|continu|proceed|driv|keep|travel|carry|stay|"
    r"straight|remain|maintain|hold|follow|emergency|hard|full|slam|brak|apply|applying|stop|come|comes|coming|"
    r"came|bring|halt|wait|park|pull|slow|decelerat|reduc|lower|ease|eased|accelerat|speed|increas|rais|pick|"
    r"gain|steady|constant|unchanged|cruis)")

#: Sentences (with the conditional flag their opening gives) kept by :func:`read_commands_many` at most.
_CACHE_MAX = 1 << 18


class CommandReader:
    """:func:`read_commands` for many strategies, reading each distinct sentence and clause once (a
    clause with no word a cue can start with is not looked into); strategies whose cues come out the
    same, in the same order, share one reading (``readings[i]``). Nothing carries over from one
    sentence to the next, so a strategy's cues are its sentences' cues in order."""

    def __init__(self) -> None:
        self.readings: list[Reading] = []
        self._sentences: dict[str, tuple[tuple[int, str], ...]] = {}
        self._clauses: dict[tuple[str, bool], tuple[tuple[int, str], ...]] = {}
        self._by_events: dict[tuple[tuple[int, str], ...], int] = {}

    def sentence(self, sentence: str) -> tuple[tuple[int, str], ...]:
        """The cues of one sentence of a body (:func:`body`, split as :func:`clauses` splits it), in order."""
        got = self._sentences.get(sentence)
        if got is None:
            got = ()
            s = sentence.strip()
            if s:
                conditional = bool(_CONDITION_RE.match(s))
                for clause in _CLAUSE_RE.split(s):
                    clause = clause.strip()
                    if not clause or not _CUE_START_RE.search(clause):
                        continue
                    ev = self._clauses.get((clause, conditional))
                    if ev is None:
                        if len(self._clauses) >= _CACHE_MAX:
                            self._clauses.clear()
                        ev = self._clauses[(clause, conditional)] = _clause_events(clause, conditional)
                    got += ev
            if len(self._sentences) >= _CACHE_MAX:
                self._sentences.clear()
            self._sentences[sentence] = got
        return got

    def reading(self, events: tuple[tuple[int, str], ...]) -> int:
        """The index in :attr:`readings` of the reading these cues (a strategy's, in order) give."""
        i = self._by_events.get(events)
        if i is None:
            i = self._by_events[events] = len(self.readings)
            self.readings.append(_fold(events))
        return i

    def text(self, text: str | None) -> int:
        """The index in :attr:`readings` of ``text``'s reading."""
        events: tuple[tuple[int, str], ...] = ()
        if text:
            for sentence in _SENTENCE_RE.split(" ".join(OPENING_RE.sub("", text, count=1).lower().split())):
                events += self.sentence(sentence)
        return self.reading(events)


def read_commands_many(texts: Iterable[str | None]) -> tuple[list[int], list[Reading]]:
    """:func:`read_commands` of many strategies (through a :class:`CommandReader`): per text, an index
    into the returned distinct readings. The same readings as :func:`read_commands` one by one
    (tests/annotate/test_quality_lexicon_fast.py)."""
    reader = CommandReader()
    return [reader.text(t) for t in texts], reader.readings


# -- objects -------------------------------------------------------------------------------------------
#: nuScenes detection classes (the devkit's ``category_to_detection_name``) the object lexicon names.
DETECTION_CLASSES: tuple[str, ...] = ("car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian",
                                      "motorcycle", "bicycle", "traffic_cone", "barrier")
#: "vehicle" and its synonyms name any of these.
VEHICLE_GROUP: frozenset[str] = frozenset({"car", "truck", "bus", "trailer", "construction_vehicle", "motorcycle"})

#: Mention label -> the detection classes it stands for: each class names itself, "vehicle" the group.
MENTIONS: dict[str, frozenset[str]] = {**{c: frozenset({c}) for c in DETECTION_CLASSES}, "vehicle": VEHICLE_GROUP}

#: Word (regex, singular and plural) -> the mention label it gives (a key of :data:`MENTIONS`).
OBJECT_WORDS: tuple[tuple[str, str], ...] = (
    (r"pedestrians?|people|persons?|walkers?|jaywalkers?|children|child|kids?|crossing guards?|"
     r"construction workers?|police officers?", "pedestrian"),
    (r"cyclists?|bicycles?|bikes?|bicyclists?", "bicycle"),
    (r"motorcycles?|motorbikes?|motorcyclists?|scooters?|mopeds?", "motorcycle"),
    (r"buses|bus", "bus"),
    (r"trucks?|lorr(?:y|ies)|vans?|pickups?", "truck"),
    (r"trailers?", "trailer"),
    (r"construction vehicles?|excavators?|bulldozers?|cranes?|diggers?|road rollers?", "construction_vehicle"),
    (r"(?:traffic |safety |construction |orange )?cones?|pylons?", "traffic_cone"),
    (r"barriers?|barricades?|guardrails?|jersey barriers?|road blocks?|roadblocks?", "barrier"),
    (r"cars?|sedans?|taxis?|taxi cabs?|suvs?|hatchbacks?", "car"),
    (r"vehicles?|traffic participants?|automobiles?", "vehicle"),
)
_OBJECT_RES = tuple((re.compile(rf"\b(?:{w})\b"), label) for w, label in OBJECT_WORDS)
#: Words that make an object word something else: "car park", "bus stop", "bus lane", "vehicle's lane".
_NOT_OBJECT_AFTER = re.compile(r"^(?:'s|s'| park| stop| lane| station| shelter| route| sign| signal| light)")
#: "ego vehicle", "our car": the ego is no mention.
_EGO_BEFORE = re.compile(r"(?:\bego|\bour|\bmy|\bthe driving|\bown)\s*$")


def read_objects(text: str | None) -> set[str]:
    """The mention labels (:data:`MENTIONS`) a strategy names as present: asserted mentions only ("no
    pedestrians" and "watch for cyclists who may appear" name nothing; "the ego vehicle" is the ego)."""
    out: set[str] = set()
    for clause, conditional in clauses(body(text)):
        taken: list[tuple[int, int]] = []
        for regex, label in _OBJECT_RES:
            for m in regex.finditer(clause):
                if any(a < m.end() and m.start() < b for a, b in taken):
                    continue
                taken.append((m.start(), m.end()))
                if _EGO_BEFORE.search(clause[:m.start()]) or _NOT_OBJECT_AFTER.match(clause[m.end():]):
                    continue
                before = clause[:m.start()]
                if conditional or _HEDGE_RE.search(before):
                    continue
                window = " ".join(_WORD_RE.findall(before)[-NEGATION_WINDOW:])
                if window and _NEGATOR_RE.search(window):
                    continue
                out.add(label)
    return out


__all__ = ["COMMAND_CUES", "CONDITIONS", "Cue", "DETECTION_CLASSES", "HEDGES", "NEGATORS", "NEGATION_WINDOW",
           "MENTIONS", "OBJECT_WORDS", "Reading", "VEHICLE_GROUP", "body", "clauses", "read_commands", "read_commands_many", "read_objects",
           "CommandReader"]
