"""annotate.parse: every validation rule, round trips over the vocabulary, and fuzzing."""
from __future__ import annotations

import dataclasses
import json
import random
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import schemas
from annotate import parse
from annotate.parse import parse_command, parse_command_probs, parse_strategy

OPENING = "When driving in the current scenario"
TEMPLATE = f"{OPENING}, the driving decision-making thinking process is:"
DECISION = " slow down and yield to the pedestrian at the crossing."
GOOD = TEMPLATE + DECISION

# --------------------------------------------------------------------------------------- strategy


@pytest.mark.parametrize(
    "answer",
    [
        GOOD,
        f"  \n{GOOD}\n\n",
        f"'{GOOD}'",
        f'"{GOOD}"',
        f"`{GOOD}`",
        f"\u201c{GOOD}\u201d",
        f"\u2018{GOOD}\u2019",
        f"'{GOOD}'.",  # the template's closing quote-and-period echoed
        f"**{GOOD}**",
        f"*{GOOD}*",
        f"__{GOOD}__",
        f"_{GOOD}_",
        f"**'{GOOD}'**",
        f"'**{GOOD}**'",
        f"**{OPENING}**, the driving decision-making thinking process is:{DECISION}",
    ],
)
def test_strategy_valid_forms_clean_to_the_same_text(answer):
    r = parse_strategy(answer)
    assert r.ok, r.error
    assert r.error is None
    assert r.text == GOOD


@pytest.mark.parametrize(
    "answer",
    [
        GOOD.lower(),
        GOOD.upper(),
        GOOD.replace("driving in the", "driving\n in  the"),
        f"{GOOD}\n\nSecond paragraph: watch the cyclist.",
        f"{OPENING}: keep a safe distance.",  # the colon right after the opening
        f"{OPENING}, the driving decision-making thinking process is\uff1aslow down now.",  # full-width colon
    ],
)
def test_strategy_valid_variants_keep_their_text(answer):
    r = parse_strategy(answer)
    assert r.ok, r.error
    assert r.text == answer.strip()


def test_strategy_counts_words_after_the_first_colon_after_the_opening():
    # the last colon is followed by the placeholder; the first one by a real decision
    r = parse_strategy(f"{TEMPLATE} slow down and stop: ...")
    assert r.ok, r.error
    # a colon before the opening does not count (the opening is wrong anyway)
    assert not parse_strategy(f"Answer: {GOOD}").ok


def test_strategy_needs_three_words_exactly():
    assert parse_strategy(f"{TEMPLATE} slow down now").ok
    r = parse_strategy(f"{TEMPLATE} slow down")
    assert not r.ok and "fewer than 3 words" in r.error and "got 2" in r.error


@pytest.mark.parametrize(
    "answer, reason",
    [
        ("", "empty answer"),
        (" \n\t ", "empty answer"),
        ("I would slow down because a pedestrian is crossing the street ahead.",
         'begins "I would slow down because a pedestrian i..."'),
        (f"Sure! {GOOD}", "does not begin with"),
        (GOOD.replace("scenario", "scenarios"), "does not begin with"),  # a different word
        (f"{OPENING}, the driving decision-making thinking process is slow down", "no ':'"),
        (f"'{TEMPLATE}...'.", "fewer than 3 words"),  # the echoed placeholder
        (f"{TEMPLATE} ...", "got 0"),
        (f"{TEMPLATE} --- !!! ...", "got 0"),  # punctuation is not words
        (f"'{GOOD}", "does not begin with"),  # an unmatched quote is not stripped
    ],
)
def test_strategy_invalid_forms_say_why(answer, reason):
    r = parse_strategy(answer)
    assert not r.ok
    assert r.text is None
    assert reason in r.error


def test_strategy_wrong_opening_quotes_about_forty_characters():
    answer = "x" * 100
    r = parse_strategy(answer)
    assert '"' + "x" * 40 + '..."' in r.error
    assert "x" * 41 not in r.error


# ---------------------------------------------------------------------------------------- command

CHOICE = {"direction": "LEFT_TURN", "lane": "CHANGE_LANE_LEFT", "speed": "DECELERATE", "emergency": "NO_ACTION"}
CANON = schemas.format_command(CHOICE)

VALID_COMMANDS = {
    "canonical": CANON,
    "lower case": CANON.lower(),
    "title case values": "Direction Control: Left Turn\nLane Management: Change Lane Left\n"
                         "Speed Control: Decelerate\nEmergency Control: No Action",
    "spaces for underscores": CANON.replace("_", " "),
    "hyphens for underscores": CANON.replace("_", "-"),
    "underscored labels": "direction_control: left_turn\nlane_management: change_lane_left\n"
                          "speed_control: decelerate\nemergency_control: no_action",
    "bold labels": "\n".join(f"**{ln.split(': ')[0]}**: {ln.split(': ')[1]}" for ln in CANON.splitlines()),
    "bold label and colon": "\n".join(f"**{ln.split(': ')[0]}:** {ln.split(': ')[1]}" for ln in CANON.splitlines()),
    "bold values": "\n".join(f"{ln.split(': ')[0]}: **{ln.split(': ')[1]}**" for ln in CANON.splitlines()),
    "backticks": "\n".join(f"{ln.split(': ')[0]}: `{ln.split(': ')[1]}`" for ln in CANON.splitlines()),
    "quoted values": "\n".join(f"{ln.split(': ')[0]}: '{ln.split(': ')[1]}'" for ln in CANON.splitlines()),
    "angle brackets around a real value": "\n".join(
        f"{ln.split(': ')[0]}: <{ln.split(': ')[1]}>" for ln in CANON.splitlines()),
    "code fence": f"```\n{CANON}\n```",
    "dash bullets": "\n".join("- " + ln for ln in CANON.splitlines()),
    "star bullets": "\n".join("* " + ln for ln in CANON.splitlines()),
    "numbered": "\n".join(f"{i}. {ln}" for i, ln in enumerate(CANON.splitlines(), 1)),
    "trailing punctuation": "\n".join(ln + ("." if i % 2 else ",") for i, ln in enumerate(CANON.splitlines())),
    "lines in another order": "\n".join(reversed(CANON.splitlines())),
    "chatter before and after": f"Sure, here are the commands for this scene:\n\n{CANON}\n\nDrive safely!",
    "text after the value": CANON.replace("DECELERATE", "DECELERATE (pedestrian ahead)"),
    "prose mentioning an option word": CANON.replace("NO_ACTION", "NO_ACTION (no need to brake or park)"),
    "capitals value, prose naming another option": CANON.replace(
        "LEFT_TURN", "LEFT_TURN (a right turn is not allowed here)"),
    "value on the next line": CANON.replace("Speed Control: ", "Speed Control:\n"),
    "equals sign": CANON.replace("Lane Management:", "Lane Management ="),
    "full-width colon": CANON.replace("Speed Control:", "Speed Control\uff1a"),
    "same option twice": CANON + "\nDirection Control: LEFT_TURN",
    "type-list aliases": CANON.replace("Direction Control", "Primary Direction Control")
                              .replace("Lane Management", "Lane Positioning")
                              .replace("Speed Control", "Speed Regulation"),
    "json one line": json.dumps({schemas.LABELS[c]: CHOICE[c] for c in schemas.CATEGORIES}),
    "json pretty, fenced": "```json\n" + json.dumps({schemas.LABELS[c]: CHOICE[c] for c in schemas.CATEGORIES},
                                                    indent=2) + "\n```",
    "json with aliases": json.dumps({"Primary Direction Control": "left_turn", "Lane Positioning": "change lane left",
                                     "Speed Regulation": "Decelerate", "Emergency Control": "NO_ACTION"}),
    "one line": "Direction Control: LEFT_TURN, Lane Management: CHANGE_LANE_LEFT, Speed Control: DECELERATE, "
                "Emergency Control: NO_ACTION",
}


@pytest.mark.parametrize("answer", VALID_COMMANDS.values(), ids=VALID_COMMANDS.keys())
def test_command_valid_forms(answer):
    r = parse_command(answer)
    assert r.ok, r.error
    assert r.error is None
    assert r.choices == CHOICE
    assert r.onehot.dtype == np.int8
    np.testing.assert_array_equal(r.onehot, schemas.onehot(CHOICE))


def _replace_line(cat: str, new: str) -> str:
    lines = CANON.splitlines()
    lines[schemas.CATEGORIES.index(cat)] = new
    return "\n".join(lines)


def _drop_line(cat: str) -> str:
    return "\n".join(ln for ln in CANON.splitlines() if not ln.startswith(schemas.LABELS[cat]))


INVALID_COMMANDS = {
    "empty": ("", ["empty answer"]),
    "no labels at all": ("Turn left, change to the left lane, slow down.", ["no command labels"]),
    "labels without colons": ("Direction Control LEFT_TURN\nLane Management KEEP_LANE", ["no command labels"]),
    "missing one category": (_drop_line("emergency"), ["missing: Emergency Control"]),
    "missing two categories": (_drop_line("lane").replace("Speed Control: DECELERATE", ""),
                               ["missing: Lane Management, Speed Control"]),
    "not in the dictionary": (_replace_line("direction", "Direction Control: U_TURN"),
                              ["Direction Control", "not one of its options", "LEFT_TURN, RIGHT_TURN, CONTINUE_STRAIGHT"]),
    "a word before the option": (_replace_line("direction", "Direction Control: I choose LEFT_TURN"),
                                 ["Direction Control", '"I choose LEFT_TURN"', "not one of its options"]),
    "an option prefix only": (_replace_line("lane", "Lane Management: CHANGE_LANE"),
                              ["Lane Management", "not one of its options"]),
    "a longer word": (_replace_line("emergency", "Emergency Control: PARKING"),
                      ["Emergency Control", "not one of its options"]),
    "another category's option": (_replace_line("direction", "Direction Control: KEEP_LANE"),
                                  ["Direction Control", "KEEP_LANE is an option of Lane Management"]),
    "STOP in the one-hot prompt": (_replace_line("speed", "Speed Control: STOP"),
                                   ["Speed Control", "STOP", "probability prompt only"]),
    "echoed placeholder": (_replace_line("direction", "Direction Control: <Direction Control>"),
                           ["Direction Control", "placeholder", "<Direction Control>"]),
    "whole format echoed": ("Direction Control: <Direction Control>\nLane Management: <Lane Management>\n"
                            "Speed Control: <Speed Control>\nEmergency Control: <Emergency Control>",
                            ["Direction Control: got the prompt's placeholder", "Emergency Control: got the prompt's"]),
    "no value": (_replace_line("speed", "Speed Control:"), ["Speed Control: no value"]),
    "two options on one line": (_replace_line("direction", "Direction Control: LEFT_TURN or RIGHT_TURN"),
                                ["Direction Control", "names more than one option", "LEFT_TURN, RIGHT_TURN"]),
    "two options, spaced capitals": (_replace_line("speed", "Speed Control: DECELERATE / MAINTAIN SPEED"),
                                     ["Speed Control", "names more than one option"]),
    "two options, lower-case underscored": (_replace_line("lane", "Lane Management: keep_lane, change_lane_left"),
                                            ["Lane Management", "names more than one option"]),
    "two options in prose case": (_replace_line("direction", "Direction Control: Left Turn or Right Turn"),
                                  ["Direction Control", "names more than one option", "LEFT_TURN, RIGHT_TURN"]),
    "two options in lower case": (_replace_line("direction", "Direction Control: left turn, not right turn"),
                                  ["Direction Control", "names more than one option"]),
    "two lines disagree": (CANON + "\nSpeed Control: ACCELERATE",
                           ["Speed Control", "more than once with different options", "DECELERATE, ACCELERATE"]),
    "alias line disagrees": (CANON + "\nPrimary Direction Control: RIGHT_TURN",
                             ["Direction Control", "different options"]),
    "json with a wrong value": (json.dumps({**{schemas.LABELS[c]: CHOICE[c] for c in schemas.CATEGORIES},
                                            "Lane Management": "LEFT_TURN"}),
                                ["Lane Management", "LEFT_TURN is an option of Direction Control"]),
    "probability json": (json.dumps({"Emergency Control": {"PARK": 1}}), ["Emergency Control", "not one of its options"]),
}


@pytest.mark.parametrize("answer, reasons", INVALID_COMMANDS.values(), ids=INVALID_COMMANDS.keys())
def test_command_invalid_forms_say_why(answer, reasons):
    r = parse_command(answer)
    assert not r.ok
    assert r.choices is None and r.onehot is None
    for reason in reasons:
        assert reason in r.error


def test_command_reports_every_problem_but_bounded():
    r = parse_command("Direction Control: nope\n" * 5000)
    assert not r.ok
    assert r.error.startswith("missing: Lane Management, Speed Control, Emergency Control; Direction Control:")
    assert r.error.count("Direction Control:") == 5
    assert r.error.endswith("; ... and 4995 more problem(s)")


@pytest.mark.parametrize("choice", schemas.ALL_COMBINATIONS, ids=lambda c: "-".join(c.values()))
def test_command_round_trip_all_81(choice):
    for text in (schemas.format_command(choice), schemas.format_command(choice).lower().replace("_", " ")):
        r = parse_command(text)
        assert r.ok, r.error
        assert r.choices == choice
        np.testing.assert_array_equal(r.onehot, schemas.onehot(choice))
        assert schemas.choices_from_onehot(r.onehot) == choice


def test_all_81_answers_are_distinct_one_hots():
    hots = {parse_command(schemas.format_command(c)).onehot.tobytes() for c in schemas.ALL_COMBINATIONS}
    assert len(hots) == 81


# ------------------------------------------------------------------------------------ probabilities

PROBS = {
    "emergency": {"EMERGENCY_BRAKE": 0.1, "PARK": 0.1, "NO_ACTION": 0.8},
    "direction": {"LEFT_TURN": 0.2, "RIGHT_TURN": 0.1, "CONTINUE_STRAIGHT": 0.7},
    "lane": {"KEEP_LANE": 0.9, "CHANGE_LANE_LEFT": 0.05, "CHANGE_LANE_RIGHT": 0.05},
    "speed": {"ACCELERATE": 0.1, "DECELERATE": 0.3, "MAINTAIN_SPEED": 0.2, "STOP": 0.4},
}
#: The labels of the paper's probabilistic output format, in its order.
PAPER_PROB_LABELS = {"emergency": "Emergency Control", "direction": "Primary Direction Control",
                     "lane": "Lane Management", "speed": "Speed Control"}


def _probs_json(probs=PROBS, labels=PAPER_PROB_LABELS, indent=2) -> str:
    return json.dumps({labels[c]: v for c, v in probs.items()}, indent=indent)


def _with(cat, **changes):
    return {c: ({**v, **changes} if c == cat else v) for c, v in PROBS.items()}


PAPER_PROBS = _probs_json()
VALID_PROBS = {
    "paper format": PAPER_PROBS,
    "one line": _probs_json(indent=None),
    "fenced with chatter": f"Here is my answer:\n```json\n{PAPER_PROBS}\n```\nThese reflect the scene.",
    "braces in chatter before": "Probabilities {as requested} follow:\n" + PAPER_PROBS,
    "one-hot output-format labels": _probs_json(labels=schemas.LABELS),
    "aliases and other case": _probs_json(labels={"emergency": "emergency control", "direction": "DIRECTION CONTROL",
                                                  "lane": "lane_positioning", "speed": "Speed Regulation"}),
    "option keys in other forms": PAPER_PROBS.replace('"LEFT_TURN"', '"left turn"').replace('"NO_ACTION"', '"No-Action"'),
    "numeric strings": PAPER_PROBS.replace(": 0.8", ': "0.8"').replace(": 0.4", ': " 0.4 "'),
    "integers 0 and 1": _probs_json({**PROBS, "emergency": {"EMERGENCY_BRAKE": 0, "PARK": 0, "NO_ACTION": 1}}),
    "sum within 0.01": _probs_json(_with("direction", CONTINUE_STRAIGHT=0.695)),
    "extra top-level key": json.dumps({**json.loads(PAPER_PROBS), "reasoning": "pedestrian ahead"}),
}


@pytest.mark.parametrize("answer", VALID_PROBS.values(), ids=VALID_PROBS.keys())
def test_probs_valid_forms(answer):
    r = parse_command_probs(answer)
    assert r.ok, r.error
    assert r.error is None
    assert set(r.probs) == set(schemas.CATEGORIES)
    for cat in schemas.CATEGORIES:
        assert list(r.probs[cat]) == list(schemas.PROB_OPTIONS[cat])
        assert all(isinstance(v, float) for v in r.probs[cat].values())
    assert r.choices == schemas.probs_to_choices(r.probs)
    np.testing.assert_array_equal(r.onehot, schemas.onehot(r.choices))


def test_probs_values_and_argmax_count_stop_as_deceleration():
    r = parse_command_probs(PAPER_PROBS)
    assert r.probs == PROBS
    # STOP (0.4) has no one-hot slot; it counts toward DECELERATE (0.3): 0.7 wins
    assert r.choices == {"direction": "CONTINUE_STRAIGHT", "lane": "KEEP_LANE", "speed": "DECELERATE",
                         "emergency": "NO_ACTION"}
    assert parse_command_probs(VALID_PROBS["numeric strings"]).probs == PROBS


def _without(cat, opt):
    return {c: ({k: x for k, x in v.items() if k != opt} if c == cat else v) for c, v in PROBS.items()}


INVALID_PROBS = {
    "empty": ("", ["empty answer"]),
    "no json": ("Emergency Control: NO_ACTION", ["no JSON object found"]),
    "echoed placeholder": (Path(__file__).resolve().parents[2].joinpath("prompts", "paper_command_probs.txt")
                           .read_text().split("Output Format")[1], ["not valid JSON", "<probability>"]),
    "trailing comma": (PAPER_PROBS.replace("0.8\n", "0.8,\n"), ["not valid JSON"]),
    "unclosed": (PAPER_PROBS[:-1], ["no complete JSON object", "character 0 is never closed"]),
    "no category": (json.dumps({"answer": 1}), ["names none of the command categories"]),
    "missing category": (json.dumps({PAPER_PROB_LABELS[c]: v for c, v in PROBS.items() if c != "lane"}),
                         ["missing categories: Lane Management"]),
    "missing STOP": (_probs_json(_without("speed", "STOP")), ["Speed Control: missing option(s) STOP"]),
    "unknown option": (_probs_json(_with("direction", U_TURN=0.0)), ["Direction Control", "'U_TURN' is not one of"]),
    "STOP outside speed": (_probs_json(_with("lane", STOP=0.0)), ["Lane Management", "'STOP' is not one of"]),
    "above 1": (_probs_json(_with("emergency", NO_ACTION=1.5, PARK=0, EMERGENCY_BRAKE=0)),
                ["Emergency Control: NO_ACTION = 1.5 is not a probability"]),
    "negative": (_probs_json(_with("lane", CHANGE_LANE_LEFT=-0.05, KEEP_LANE=1.0)),
                 ["Lane Management: CHANGE_LANE_LEFT = -0.05 is not a probability"]),
    "NaN": (PAPER_PROBS.replace(": 0.8", ": NaN"), ["NO_ACTION = nan"]),
    "Infinity": (PAPER_PROBS.replace(": 0.8", ": Infinity"), ["NO_ACTION = inf"]),
    "huge exponent": (PAPER_PROBS.replace(": 0.8", ": 1e999"), ["NO_ACTION = inf"]),
    "bool": (PAPER_PROBS.replace(": 0.8", ": true"), ["NO_ACTION must be a number, got true"]),
    "null": (PAPER_PROBS.replace(": 0.8", ": null"), ["NO_ACTION must be a number, got null"]),
    "percentage string": (PAPER_PROBS.replace(": 0.8", ': "80%"'), ['NO_ACTION must be a number, got "80%"']),
    "sum too low": (_probs_json(_with("direction", CONTINUE_STRAIGHT=0.6)),
                    ["Direction Control: probabilities sum to 0.9, not 1"]),
    "sum just outside": (_probs_json(_with("direction", CONTINUE_STRAIGHT=0.712)), ["sum to 1.012"]),
    "category not an object": (json.dumps({**json.loads(PAPER_PROBS), "Speed Control": "DECELERATE"}),
                               ["Speed Control: expected an object", "got str"]),
    "category twice under two labels": (json.dumps({**json.loads(PAPER_PROBS), "Speed Regulation": PROBS["speed"]}),
                                        ["Speed Control: given twice"]),
    "duplicate key": (PAPER_PROBS.replace('"PARK": 0.1', '"PARK": 0.1, "PARK": 0.1'), ["'PARK' appears twice"]),
    "option twice in two forms": (PAPER_PROBS.replace('"PARK": 0.1', '"PARK": 0.05, "park": 0.05'),
                                  ["Emergency Control: option PARK given twice"]),
}


@pytest.mark.parametrize("answer, reasons", INVALID_PROBS.values(), ids=INVALID_PROBS.keys())
def test_probs_invalid_forms_say_why(answer, reasons):
    r = parse_command_probs(answer)
    assert not r.ok
    assert r.probs is None and r.choices is None and r.onehot is None
    for reason in reasons:
        assert reason in r.error


def test_probs_takes_the_first_object_naming_a_category():
    other = _probs_json(_with("direction", LEFT_TURN=0.8, CONTINUE_STRAIGHT=0.1))
    r = parse_command_probs(f"Format: {{\"note\": 1}}\n{PAPER_PROBS}\nor maybe\n{other}")
    assert r.ok and r.choices["direction"] == "CONTINUE_STRAIGHT"


def test_probs_reads_braces_inside_strings_correctly():
    text = json.dumps({"reasoning": "a } and a \" and a {", **json.loads(PAPER_PROBS)})
    assert parse_command_probs(text).ok


@pytest.mark.parametrize("choice", schemas.ALL_COMBINATIONS, ids=lambda c: "-".join(c.values()))
def test_probs_round_trip_all_81(choice):
    probs = {cat: {o: (0.7 if o == choice[cat] else 0.3 / (len(opts) - 1)) for o in opts}
             for cat, opts in schemas.PROB_OPTIONS.items()}
    r = parse_command_probs(json.dumps({schemas.LABELS[c]: probs[c] for c in schemas.CATEGORIES}))
    assert r.ok, r.error
    assert r.choices == choice
    np.testing.assert_array_equal(r.onehot, schemas.onehot(choice))


# ------------------------------------------------------------------------------ results and inputs

PARSERS = (parse_strategy, parse_command, parse_command_probs)


@pytest.mark.parametrize("parser", PARSERS)
@pytest.mark.parametrize("value", [None, 5, 1.5, b"When driving", ["x"], {"a": 1}])
def test_non_strings_are_refused_not_raised(parser, value):
    r = parser(value)
    assert not r.ok
    assert f"not a string (got {type(value).__name__})" in r.error


def test_results_are_frozen_and_one_hots_read_only():
    s, c, p = parse_strategy(GOOD), parse_command(CANON), parse_command_probs(PAPER_PROBS)
    for r in (s, c, p):
        with pytest.raises(dataclasses.FrozenInstanceError):
            r.ok = False  # type: ignore[misc]
    for r in (c, p):
        with pytest.raises(ValueError):
            r.onehot[0] = 1


def test_vocabulary_is_not_copied_into_the_parser():
    source = Path(parse.__file__).read_text()
    for cat, opts in schemas.PROB_OPTIONS.items():
        for opt in opts:
            if "_" in opt:
                assert opt not in source, f"{opt} is written in annotate/parse.py: use schemas.OPTIONS"


@pytest.mark.parametrize("parser", PARSERS)
def test_large_garbage_returns(parser):
    rng = random.Random(0)
    alphabet = "{}[]\"'\\:*_`<>- \n\tabcXYZ019.,"
    samples = [
        "".join(rng.choice(alphabet) for _ in range(200_000)),
        "{" * 200_000,
        "Direction Control: **" * 10_000,
        '{"Speed Control": ' * 12_000,
        OPENING + ":" * 200_000,
        '{"x": ' + "[" * 60_000 + "]" * 60_000 + "}",
    ]
    for text in samples:
        assert not parser(text).ok


# ------------------------------------------------------------------------------------------ fuzzing


def _check_invariants(r) -> None:
    """What every result must satisfy, whatever the input."""
    assert isinstance(r.ok, bool)
    if not r.ok:
        assert isinstance(r.error, str) and r.error
        return
    assert r.error is None
    if isinstance(r, parse.StrategyResult):
        assert " ".join(r.text.split()).lower().startswith(OPENING.lower())
        return
    assert r.onehot.shape == (schemas.ONEHOT_SIZE,) and r.onehot.dtype == np.int8
    offset = 0
    for cat in schemas.CATEGORIES:
        n = len(schemas.OPTIONS[cat])
        assert r.onehot[offset:offset + n].sum() == 1
        offset += n
    assert schemas.choices_from_onehot(r.onehot) == r.choices


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=400))
def test_fuzz_random_text_never_raises(text):
    for parser in PARSERS:
        _check_invariants(parser(text))


_EDIT_ALPHABET = st.sampled_from(list("{}[]\":'`*_-<> \n\t,.=") + ["\u201c", "\u00e9", "\x00"]) | st.characters()


@st.composite
def _mutated(draw, base: str) -> str:
    """A valid answer with a few random character edits (insert, delete, replace, case flip)."""
    chars = list(base)
    for _ in range(draw(st.integers(0, 6))):
        if not chars:
            break
        i = draw(st.integers(0, len(chars) - 1))
        op = draw(st.sampled_from(("insert", "delete", "replace", "case")))
        if op == "insert":
            chars.insert(i, draw(_EDIT_ALPHABET))
        elif op == "delete":
            del chars[i]
        elif op == "replace":
            chars[i] = draw(_EDIT_ALPHABET)
        else:
            chars[i] = chars[i].swapcase()
    return "".join(chars)


_VALID_ANSWERS = st.one_of(
    st.sampled_from(schemas.ALL_COMBINATIONS).map(schemas.format_command),
    st.sampled_from(list(VALID_COMMANDS.values())),
    st.sampled_from(list(VALID_PROBS.values())),
    st.just(GOOD), st.just(f"'{GOOD}'."),
)


@settings(max_examples=300, deadline=None)
@given(_VALID_ANSWERS.flatmap(_mutated))
def test_fuzz_mutated_valid_answers_never_raise(text):
    for parser in PARSERS:
        _check_invariants(parser(text))


# chatter without ':' or '=' cannot hold a label, so it may not change the answer's meaning
_CHATTER = st.text(alphabet=st.characters(blacklist_characters=":=\uff1a", blacklist_categories=("Cs",)), max_size=80)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(schemas.ALL_COMBINATIONS), _CHATTER, _CHATTER)
def test_fuzz_chatter_around_a_command_keeps_its_meaning(choice, before, after):
    r = parse_command(f"{before}\n{schemas.format_command(choice)}\n{after}")
    assert r.ok, r.error
    assert r.choices == choice


_PROB = st.integers(0, 1000)


@settings(max_examples=200, deadline=None)
@given(st.fixed_dictionaries({cat: st.lists(_PROB, min_size=len(opts), max_size=len(opts)).filter(any)
                              for cat, opts in schemas.PROB_OPTIONS.items()}))
def test_fuzz_any_distribution_is_read_back(weights):
    probs = {cat: {o: w / sum(ws) for o, w in zip(schemas.PROB_OPTIONS[cat], ws)} for cat, ws in weights.items()}
    r = parse_command_probs(_probs_json(probs))
    assert r.ok, r.error
    for cat in schemas.CATEGORIES:
        for o, p in probs[cat].items():
            assert r.probs[cat][o] == pytest.approx(p)
    assert r.choices == schemas.probs_to_choices(probs)
    _check_invariants(r)

