"""RECIPE_GRPO is the recipe that benchmarks/RESULTS.md's "RL that climbs" rule chose."""

import json
import re
from pathlib import Path

from torchrl_extoken.recipes import RECIPE_GRPO

RESULTS = Path(__file__).parents[1] / "benchmarks" / "RESULTS.md"


def test_recipe_grpo_is_the_one_results_md_names():
    text = RESULTS.read_text()
    named = re.findall(r"^RECIPE_GRPO = `(\{.*\})`$", text, flags=re.M)
    assert len(named) == 1, "RESULTS.md names RECIPE_GRPO once (make_results.py, rl_climb)"
    recorded = json.loads(named[0])
    as_json = json.loads(json.dumps(RECIPE_GRPO))  # tuples are lists in the record
    assert as_json == recorded
