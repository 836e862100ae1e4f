"""The docs' references to tests name tests that exist (docs/failure-modes.md cites one per failure mode), and the
success rates their prose gives for the reported seeds are those of a committed result file."""

import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = re.compile(r"(?:tests/)?(test_\w+\.py)::(test_\w+)")


def _defines(file: str, test: str) -> bool:
    path = ROOT / "tests" / file
    return path.is_file() and re.search(rf"^\s*def {test}\(", path.read_text(), re.MULTILINE) is not None


def test_every_test_the_docs_name_exists():
    """Every `tests/<file>.py::<test>` in README.md and docs/ is a test function of that file (a renamed test left
    failure-modes.md citing `test_an_inertial_without_mass_or_inertia_is_refused_naming_the_link`)."""
    documents = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    references = sorted({(doc.name, *match) for doc in documents for match in REFERENCE.findall(doc.read_text())})
    assert len({(file, test) for _, file, test in references}) > 30  # failure-modes.md alone cites more
    missing = [f"{doc}: {file}::{test}" for doc, file, test in references if not _defines(file, test)]
    assert not missing, missing


# "ends at 18 / 52 / 74 %", "(final 84 / 98 / 54 %)", "74 / 0 / 94 % on seeds 0-2": a claim about the reported seeds
SEED_CLAIM = re.compile(r"(?:(?:ends at|final) (\d+) / (\d+) / (\d+) ?%)"
                        r"|(?:(\d+) / (\d+) / (\d+) ?% on seeds 0-2(?!,? measured before))")


def _reported_success_rates() -> dict[tuple[int, int, int], list[str]]:
    """Success rates in % of seeds 0, 1, 2 -> the result files whose runs have them."""
    rates: dict[tuple[int, int, int], list[str]] = {}
    for path in sorted((ROOT / "benchmarks" / "results").glob("*.json")):
        runs = (json.loads(path.read_text()).get("results") or {}).get("runs") or []
        by_seed = {run.get("seed"): run for run in runs if isinstance(run, dict) and "success_rate" in run}
        if {0, 1, 2} <= set(by_seed):
            triplet = tuple(round(100 * by_seed[seed]["success_rate"]) for seed in (0, 1, 2))
            rates.setdefault(triplet, []).append(path.name)
    return rates


def test_prose_success_rates_of_the_reported_seeds_are_those_of_a_result_file():
    """A success-rate triplet the prose gives for seeds 0-2 ("ends at a / b / c %", "final a / b / c %",
    "a / b / c % on seeds 0-2", outside the generated tables) is the rounded success of seeds 0, 1, 2 of a committed
    result file: a rerun that changes a file's figures fails here until the prose follows. Figures the prose marks as
    older ("on seeds 0-2, measured before ...") are not checked."""
    rates = _reported_success_rates()
    assert len(rates) >= 10
    claims, stale = 0, []
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]:
        prose = re.sub(r"<!-- report:.*?<!-- /report:[^>]*-->", "", doc.read_text(), flags=re.S).replace("\n", " ")
        for match in SEED_CLAIM.finditer(prose):
            triplet = tuple(int(value) for value in match.groups() if value is not None)
            claims += 1
            if triplet not in rates:
                stale.append(f"{doc.relative_to(ROOT)}: {match.group(0)!r}")
    assert claims >= 3  # docs/experiments/ball_in_cup.md makes 5 (the pattern still finds them)
    assert not stale, f"no result file has these success rates on seeds 0-2: {stale}"
