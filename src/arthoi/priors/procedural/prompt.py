"""Parse a free-text prompt into (category, action).

"Open the fridge, find what you need." -> ("fridge", "open");
"Close the laptop screen gently." -> ("laptop", "close").
"""

from __future__ import annotations

import re

from arthoi.errors import PromptError

CATEGORIES = ["cabinet", "drawer", "fridge", "microwave", "laptop", "washing_machine", "box"]

# Phrases are matched on word boundaries; longer phrases first so "washing machine" wins.
_OBJECT_WORDS = {
    "washing_machine": ["washing machine", "washer", "laundry machine", "front loader"],
    "fridge": ["fridge", "refrigerator", "freezer", "icebox"],
    "microwave": ["microwave oven", "microwave"],
    "laptop": ["laptop", "notebook computer", "macbook", "notebook"],
    "drawer": ["chest of drawers", "drawer unit", "drawers", "drawer", "dresser", "nightstand"],
    "cabinet": ["cabinet", "cupboard", "wardrobe", "closet", "locker"],
    "box": ["box", "crate", "carton", "package", "parcel", "chest"],
}

_ACTION_WORDS = {
    "open": ["open", "opens", "opening", "pull open", "unlatch"],
    "close": ["close", "closes", "closing", "shut", "shuts", "shutting", "push closed"],
    "push": ["push", "pushes", "pushing", "shove", "slide away"],
    "pull": ["pull", "pulls", "pulling", "drag", "drags", "draw", "draws"],
}

# Which actions each category supports (articulated: open/close; rigid box: push/pull).
ACTIONS = {c: ("open", "close") for c in CATEGORIES if c != "box"}
ACTIONS["box"] = ("push", "pull")


def _find(text: str, table: dict[str, list[str]]) -> list[tuple[int, str]]:
    hits = []
    for key, words in table.items():
        for w in sorted(words, key=len, reverse=True):
            m = re.search(r"\b" + re.escape(w) + r"\b", text)
            if m:
                hits.append((m.start(), key))
                break
    return sorted(hits)


def parse_prompt(prompt: str, category: str | None = None) -> tuple[str, str]:
    """Return (category, action) for ``prompt``.

    Args:
        prompt: free text naming an object and an action.
        category: if given, overrides the object named in the prompt (which may then be absent).
    Raises:
        PromptError: listing what is supported when the object or the action is unknown.
    """
    text = " ".join(prompt.lower().replace("_", " ").split())
    if category is not None and category not in CATEGORIES:
        raise PromptError(f"unknown category {category!r}; supported: {', '.join(CATEGORIES)}")
    if category is None:
        objects = _find(text, _OBJECT_WORDS)
        if not objects:
            raise PromptError(
                f"prompt {prompt!r} names no supported object; supported: "
                + ", ".join(CATEGORIES).replace("_", " ")
                + " (or pass --category)")
        category = objects[0][1]
    actions = _find(text, _ACTION_WORDS)
    # "pull open" / "push closed" name the articulated action, not a rigid push/pull.
    valid = [a for _, a in actions if a in ACTIONS[category]]
    if not valid and category != "box" and actions:
        mapped = {"pull": "open", "push": "close"}
        valid = [mapped[a] for _, a in actions if a in mapped]
    if not valid:
        raise PromptError(
            f"prompt {prompt!r} names no supported action for a {category.replace('_', ' ')}; "
            f"supported: {', '.join(ACTIONS[category])}")
    return category, valid[0]
