"""Study checks: what the model's field checks of a study file cannot see.

In: a :class:`~server.study.Study` that passed its field checks, and the function that
resolves scenario names. Out: the problems (server/problems.py ``Problem``: field, value that
arrived, what is allowed), each naming its field as scenarios do; ``load_study`` raises them
as one StudyError. The checks: names and their rules, texts not empty and within
MAX_STUDY_TEXT, the counts within their limits, each condition's scenario found and valid
with its overrides (with the scenario's own rules and messages), each operator model, the
practice, the questionnaires and their items.

Every message (one StudyError, 422, every problem as ``{"field", "value", "message"}``):
  ``toml``: not valid TOML; ``study``: expected a table (a study); any key: ``Field
  required``, ``unknown key in PARENT; allowed: ...``, ``must be one of ...``, ``must be <= N
  (the limit NAME)``, pydantic's type message. Then the cross checks: ``name``: a study name
  is NAME_RULE; a text: ``must not be empty``, ``at most 100000 characters (the limit
  MAX_STUDY_TEXT)``; ``conditions``: ``a study needs at least one condition``, ``at most 16
  conditions (the limit MAX_CONDITIONS)``; ``conditions[i].name``: the NAME rule, ``repeats
  conditions[j].name 'x' (...)``; ``conditions[i].scenario``: ``no scenario of that name``,
  ``the scenario does not validate: ...``; ``conditions[i].overrides.FIELD``: the scenario's
  own problem; ``conditions[i].operator``: ``must not be empty``, ``not a valid operator
  model: ...``; ``design.practice``: ``must name a condition (a, b) or be an inline condition
  table``, ``must be a condition's name or an inline condition table``;
  ``design.practice.KEY``: as a condition's, and ``design.practice.name``: ``an inline
  practice takes a name apart from the conditions' ...``; ``questionnaires``: ``at most 20
  questionnaires (the limit MAX_QUESTIONNAIRES)``; ``questionnaires[i].name``: the NAME
  rule, ``'tlx-weights' is the weighted TLX's comparisons step: choose another``, ``repeats
  questionnaires[j].name``; ``questionnaires[i].nasa_tlx``: ``questionnaires[j] has the
  NASA-TLX already: one per study ...``; ``questionnaires[i].weighted``: ``the weighted TLX
  needs nasa_tlx = true``; ``questionnaires[i]``: ``an empty questionnaire: set nasa_tlx =
  true or add items``; ``questionnaires[i].items``: ``at most 100 items (the limit
  MAX_ITEMS)``; ``questionnaires[i].items[j].name``: the item rule, ``a TLX item or a
  trials.csv column takes that name (reserved: ...)``, ``repeats FIELD (item names are
  unique in a study, compared without case)``; ``...items[j].points`` / ``.anchors`` of a
  text item: ``only likert items have it``. The field checks and the cross checks are two
  passes: the cross checks run when the field checks pass.
"""

from __future__ import annotations

from server.errors import NotFound
from server.operator import with_operator
from server.problems import Problem, ScenarioError
from server.questionnaires import TLX_WEIGHTS
from server.study import (
    ITEM_NAME,
    ITEM_NAME_RULE,
    MAX_CONDITIONS,
    MAX_ITEMS,
    MAX_QUESTIONNAIRES,
    MAX_STUDY_TEXT,
    NAME,
    NAME_RULE,
    RESERVED_NAMES,
    RESERVED_PREFIXES,
    Condition,
    Item,
    Scenarios,
    Study,
    with_overrides,
)


def check_study(study: Study, scenarios: Scenarios) -> list[Problem]:
    """The cross checks of a study that passed its field checks: names, counts, texts,
    each condition's scenario, the practice, the questionnaires' items."""
    problems: list[Problem] = []
    if not NAME.fullmatch(study.name):
        problems.append(Problem("name", study.name, f"a study name is {NAME_RULE}"))
    for field, text in (("title", study.title), ("consent", study.consent)):
        problems += _text(field, text)
    problems += _text("description", study.description, empty=True)
    for i, page in enumerate(study.instructions):
        problems += _text(f"instructions[{i}]", page)
    problems += _check_conditions(study, scenarios)
    problems += _check_practice(study, scenarios)
    problems += _check_questionnaires(study)
    return problems


def _text(field: str, text: str, empty: bool = False) -> list[Problem]:
    if not empty and not text.strip():
        return [Problem(field, text, "must not be empty")]
    if len(text) > MAX_STUDY_TEXT:
        return [
            Problem(
                field,
                f"{len(text)} characters",
                f"at most {MAX_STUDY_TEXT} characters (the limit MAX_STUDY_TEXT)",
            )
        ]
    return []


def _check_conditions(study: Study, scenarios: Scenarios) -> list[Problem]:
    problems: list[Problem] = []
    if not study.conditions:
        problems.append(Problem("conditions", [], "a study needs at least one condition"))
    if len(study.conditions) > MAX_CONDITIONS:
        problems.append(
            Problem(
                "conditions",
                f"{len(study.conditions)} conditions",
                f"at most {MAX_CONDITIONS} conditions (the limit MAX_CONDITIONS)",
            )
        )
    seen: dict[str, int] = {}
    for i, c in enumerate(study.conditions):
        problems += _check_condition(f"conditions[{i}]", c, scenarios)
        key = c.name.casefold()
        if key in seen:
            j = seen[key]
            problems.append(
                Problem(
                    f"conditions[{i}].name",
                    c.name,
                    f"repeats conditions[{j}].name {study.conditions[j].name!r} "
                    "(condition names are unique, compared without case)",
                )
            )
        seen.setdefault(key, i)
    return problems


def _check_condition(field: str, c: Condition, scenarios: Scenarios) -> list[Problem]:
    """The condition's name, its scenario, its overrides and its operator."""
    problems: list[Problem] = []
    if not NAME.fullmatch(c.name):
        problems.append(Problem(f"{field}.name", c.name, f"a condition name is {NAME_RULE}"))
    try:
        base = scenarios(c.scenario)
    except (KeyError, NotFound):
        return [*problems, Problem(f"{field}.scenario", c.scenario, "no scenario of that name")]
    except ScenarioError as exc:
        msg = "the scenario does not validate: " + "; ".join(map(str, exc.problems))
        return [*problems, Problem(f"{field}.scenario", c.scenario, msg)]
    try:
        scenario = with_overrides(base, c.overrides, field)
    except ScenarioError as exc:
        return problems + [
            Problem(
                f"{field}.overrides.{p.field}",
                p.value,
                p.message.replace("in the top level", "at the scenario's top level"),
            )
            for p in exc.problems
        ]
    if c.operator is not None and not c.operator.strip():
        problems.append(Problem(f"{field}.operator", c.operator, "must not be empty"))
    elif c.operator is not None:
        try:
            with_operator(scenario, c.operator)
        except ScenarioError as exc:
            msg = "not a valid operator model: " + "; ".join(map(str, exc.problems))
            problems.append(Problem(f"{field}.operator", c.operator, msg))
    return problems


def _check_practice(study: Study, scenarios: Scenarios) -> list[Problem]:
    practice = study.design.practice
    names = [c.name for c in study.conditions]
    if isinstance(practice, str):
        if practice not in names:
            return [
                Problem(
                    "design.practice",
                    practice,
                    f"must name a condition ({', '.join(names)}) or be an inline condition table",
                )
            ]
        return []
    if practice is None:
        return []
    problems = _check_condition("design.practice", practice, scenarios)
    if practice.name.casefold() in (n.casefold() for n in names):
        problems.append(
            Problem(
                "design.practice.name",
                practice.name,
                "an inline practice takes a name apart from the conditions' (or give the "
                'condition\'s name alone: practice = "NAME")',
            )
        )
    return problems


def _check_questionnaires(study: Study) -> list[Problem]:
    problems: list[Problem] = []
    qs = study.questionnaires
    if len(qs) > MAX_QUESTIONNAIRES:
        problems.append(
            Problem(
                "questionnaires",
                f"{len(qs)} questionnaires",
                f"at most {MAX_QUESTIONNAIRES} questionnaires (the limit MAX_QUESTIONNAIRES)",
            )
        )
    names: dict[str, int] = {}
    items: dict[str, str] = {}
    tlx: int | None = None
    for i, q in enumerate(qs):
        field = f"questionnaires[{i}]"
        if not NAME.fullmatch(q.name):
            problems.append(
                Problem(f"{field}.name", q.name, f"a questionnaire name is {NAME_RULE}")
            )
        elif q.name.casefold() == TLX_WEIGHTS:
            problems.append(
                Problem(
                    f"{field}.name",
                    q.name,
                    f"{TLX_WEIGHTS!r} is the weighted TLX's comparisons step: choose another",
                )
            )
        key = q.name.casefold()
        if key in names:
            problems.append(
                Problem(f"{field}.name", q.name, f"repeats questionnaires[{names[key]}].name")
            )
        names.setdefault(key, i)
        if q.nasa_tlx:
            if tlx is not None:
                problems.append(
                    Problem(
                        f"{field}.nasa_tlx",
                        True,
                        f"questionnaires[{tlx}] has the NASA-TLX already: one per study (its "
                        "items become the tlx_* columns)",
                    )
                )
            tlx = i if tlx is None else tlx
        elif q.weighted:
            problems.append(
                Problem(f"{field}.weighted", True, "the weighted TLX needs nasa_tlx = true")
            )
        if not q.nasa_tlx and not q.items:
            problems.append(
                Problem(field, q.name, "an empty questionnaire: set nasa_tlx = true or add items")
            )
        if len(q.items) > MAX_ITEMS:
            problems.append(
                Problem(
                    f"{field}.items",
                    f"{len(q.items)} items",
                    f"at most {MAX_ITEMS} items (the limit MAX_ITEMS)",
                )
            )
        for j, item in enumerate(q.items):
            problems += _check_item(f"{field}.items[{j}]", item, items)
    return problems


def _check_item(field: str, item: Item, seen: dict[str, str]) -> list[Problem]:
    problems = _text(f"{field}.label", item.label)
    key = item.name.casefold()
    if not ITEM_NAME.fullmatch(item.name):
        problems.append(Problem(f"{field}.name", item.name, f"an item name is {ITEM_NAME_RULE}"))
    elif key in RESERVED_NAMES or key.startswith(RESERVED_PREFIXES):
        problems.append(
            Problem(
                f"{field}.name",
                item.name,
                "a TLX item or a trials.csv column takes that name (reserved: "
                f"{', '.join(RESERVED_NAMES)} and names starting with "
                f"{', '.join(RESERVED_PREFIXES)})",
            )
        )
    if key in seen:
        problems.append(
            Problem(
                f"{field}.name",
                item.name,
                f"repeats {seen[key]} (item names are unique in a study, compared without case)",
            )
        )
    seen.setdefault(key, f"{field}.name")
    if item.kind == "text":  # by value: a dumped text item carries the default points
        for key_, default in (("points", Item.model_fields["points"].default), ("anchors", None)):
            if getattr(item, key_) != default:
                problems.append(
                    Problem(f"{field}.{key_}", getattr(item, key_), "only likert items have it")
                )
    return problems
