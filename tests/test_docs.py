"""The docs' references to tests name tests that exist (docs/failure-modes.md cites one per failure mode)."""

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
