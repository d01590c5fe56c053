"""docs/method.md against the code and the paper: its names resolve, and every equation citation follows one scheme.

The scheme: ``eq. (N)`` with the paper's own number ``N`` (a sub-equation with its letter, ``eq. (21f)``).  An
equation of another paper is cited as ``eq. (N) of <Author>`` (e.g. Raković's algorithm in ``invariant.py``).
"""

from __future__ import annotations

import dataclasses
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "method.md"
PACKAGE = ROOT / "src" / "granmpc"
#: every module of the package (the core, the study engine and the reproduction) and the pages beside the code
CORE = (PACKAGE, PACKAGE / "qp", PACKAGE / "solvers", PACKAGE / "study", PACKAGE / "study" / "reproduction")
PAGES = (ROOT / "README.md", *sorted(p for p in (ROOT / "docs").glob("*.md") if p.name != "method.md"))

#: the paper's equation numbers (IFAC 2020), each with its sub-equation letters ("" for an equation without any)
PAPER_EQUATIONS = {
    1: "ab", 2: "", 3: "abcdefgh", 4: "", 5: "ab", 6: "", 7: "", 8: "", 9: "", 10: "ab", 11: "", 12: "ab",
    13: "ab", 14: "", 15: "", 16: "", 17: "", 18: "ab", 19: "", 20: "ab", 21: "abcdefghijk", 22: "", 23: "",
    24: "", 25: "", 26: "", 27: "", 28: "", 29: "ab", 30: "", 31: "",
}

#: a citation in the scheme: "eq." then one space (or a line break) then "(N)"; group 1 is N
CITATION = re.compile(r"(?<![A-Za-z_])eq\.(?: |\n[ \t]*)\((\d+[a-z]?)\)")
#: a citation of another paper's equation (exempt from the paper's numbering)
FOREIGN = re.compile(r"(?<![A-Za-z_])eq\.(?: |\n[ \t]*)\((\d+[a-z]?)\) of [A-Z]")
#: other spellings of an equation citation
WRONG = [
    re.compile(r"(?<![A-Za-z_])(?:Eqs?|EQS?|[Ee]quations?)\b\.?\s*[(\[]?\s*\d"),  # Eq. 7, equation (3), Eqs. (6)
    re.compile(r"(?<![A-Za-z_])(?:Eqs?|EQS?)\.\s"),  # Eq. ``label``
    re.compile(r"(?<![A-Za-z_])eqs\.\s"),  # eqs. (6)-(7), eqs. ``label``
    re.compile(r"(?<![A-Za-z_])eqs?\s+\("),  # eq (7), (eq (7)
    re.compile(r"(?<![A-Za-z_])eqs?\.(?=[(\d])"),  # eq.(7), eq.7
    re.compile(r"(?<![A-Za-z_])eq\.(?=\s)(?!\s+\(\d+[a-z]?\))"),  # eq. ``label``, eq. 7, eq. (7a-b)
    re.compile(r"(?<![A-Za-z_])eq\.(?:  +|\t)\("),  # eq.  (7)
    re.compile(r"[Ee]quations?\s+``"),  # equation ``label``
]


def _source_files() -> list[Path]:
    files = [p for d in CORE for p in sorted(d.glob("*.py"))] + list(PAGES)
    assert len(files) > 30, f"expected the package's modules under {PACKAGE}; found {len(files)}"
    return files


def _wrong_spellings(text: str) -> list[str]:
    out = []
    for pattern in WRONG:
        for m in pattern.finditer(text):
            line = text.count("\n", 0, m.start()) + 1
            out.append(f"line {line}: {text[m.start():m.start() + 40]!r}")
    return out


def _paper_citations(text: str) -> set[str]:
    foreign = {m.start() for m in FOREIGN.finditer(text)}
    return {m.group(1) for m in CITATION.finditer(text) if m.start() not in foreign}


def _is_paper_equation(number: str) -> bool:
    m = re.fullmatch(r"(\d+)([a-z]?)", number)
    letters = PAPER_EQUATIONS.get(int(m.group(1)))
    return letters is not None and (m.group(2) in letters if m.group(2) else True)


@pytest.fixture(scope="module")
def doc() -> str:
    return DOC.read_text(encoding="utf-8")


@pytest.fixture(scope="module")
def sources() -> dict[str, str]:
    return {str(p.relative_to(ROOT)): p.read_text(encoding="utf-8") for p in _source_files()}


def _resolve(name: str):
    """The object a dotted ``granmpc.`` name stands for: the longest importable module, then attributes (a dataclass
    field without a default counts as an attribute of its class)."""
    parts = name.split(".")
    obj, rest = None, []
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        rest = parts[i:]
        break
    assert obj is not None, f"{name}: no importable module"
    for attr in rest:
        if hasattr(obj, attr):
            obj = getattr(obj, attr)
        elif dataclasses.is_dataclass(obj) and attr in {f.name for f in dataclasses.fields(obj)}:
            obj = next(f for f in dataclasses.fields(obj) if f.name == attr)
        else:
            raise AssertionError(f"{name}: {type(obj).__name__} {getattr(obj, '__name__', obj)!r} has no {attr!r}")
    return obj


def test_every_dotted_name_on_the_page_resolves(doc):
    spans = [s for s in re.findall(r"`([^`\n]+)`", doc) if s.startswith("granmpc.")]
    assert len(set(spans)) >= 80, f"the page should name the code beside the equations; it names {len(set(spans))}"
    malformed = [s for s in spans if not re.fullmatch(r"granmpc(?:\.[A-Za-z_][A-Za-z0-9_]*)+", s)]
    assert not malformed, f"backticked granmpc names must be plain dotted names: {malformed}"
    for name in sorted(set(spans)):
        _resolve(name)
    # the check itself catches a wrong name
    with pytest.raises(AssertionError):
        _resolve("granmpc.tightening.RobustTighteningg")
    with pytest.raises(AssertionError):
        _resolve("granmpc.models.LinearModel.no_such_attribute")


def test_the_page_cites_the_paper_in_one_scheme(doc):
    assert not _wrong_spellings(doc), _wrong_spellings(doc)
    cited = _paper_citations(doc)
    assert {"1a", "1b", "3g", "10a", "10b", "11", "14", "20b", "21", "23"} <= cited
    wrong = sorted(n for n in cited if not _is_paper_equation(n))
    assert not wrong, f"docs/method.md cites equations the paper does not have: {wrong}"


def test_docstrings_cite_the_paper_in_the_same_scheme(sources):
    bad = {f: w for f, text in sources.items() if (w := _wrong_spellings(text))}
    assert not bad, f"equation citations not written 'eq. (N)': {bad}"
    wrong = {f: sorted(n for n in _paper_citations(text) if not _is_paper_equation(n)) for f, text in sources.items()}
    wrong = {f: n for f, n in wrong.items() if n}
    assert not wrong, f"citations of equations the paper does not have: {wrong}"


def test_the_page_covers_every_equation_the_code_cites(doc, sources):
    in_code: dict[str, list[str]] = {}
    for f, text in sources.items():
        for n in _paper_citations(text):
            in_code.setdefault(n, []).append(f)
    assert len(in_code) >= 10, f"the code should cite the paper's equations; found {sorted(in_code)}"
    missing = {n: files for n, files in in_code.items() if n not in _paper_citations(doc)}
    assert not missing, f"cited in the code but not on docs/method.md: {missing}"


def test_the_page_links_only_to_pages_in_docs(doc):
    links = re.findall(r"\]\(([^)\s]+)\)", doc)
    assert links, "the page should point to the guarantees"
    for target in links:
        path = target.split("#", 1)[0]
        assert not re.match(r"[a-z]+:", target) and path.endswith(".md") and "/" not in path, target
        assert (DOC.parent / path).is_file(), f"link to a missing page: {target}"


@pytest.mark.parametrize("text, ok", [
    ("paper eq. (21f) and eq. (3g)", True),
    ("eq.\n    (24))", True),
    ("(eq. (13) of Raković)", True),
    ("paper eq. ``tightcons``", False),
    ("(eq (13)", False),
    ("Eq. 7", False),
    ("equation (3)", False),
    ("eqs. (6)", False),
    ("eq. 7", False),
    ("eq.(7)", False),
    ("eq. modifiedocp", False),
    ("eq.  (7)", False),
    ("A_eq.tocsc(), eqs.append(x), eq.sum()", True),
])
def test_the_scheme_check_itself(text, ok):
    assert (not _wrong_spellings(text)) is ok
