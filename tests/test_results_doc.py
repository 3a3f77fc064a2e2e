"""``docs/results.md`` says where the campaign stands (issue 18): its session log keeps one entry
per working session, newest first, back to session 10, where the campaign started, and its summary
is as of the newest. A heading cut by an edit (session 32 cut session 31's to its subtitle), an
entry added out of order or a placeholder left by a session cut off before its stop (session 33's
``STOP_PLACEHOLDER``) fails here."""

from __future__ import annotations

import re
from pathlib import Path

DOC = Path(__file__).resolve().parents[1] / "docs" / "results.md"
HEADING = re.compile(r"^### Session (\d+) \(2026-\d\d-\d\d[^)]*\): \S", re.M)


def problems(text: str) -> list[str]:
    got = [int(m.group(1)) for m in HEADING.finditer(text)]
    out = []
    if not got or got != list(range(got[0], 9, -1)):
        out.append(f"session entries not one per session, newest first, to 10: {got}")
    for ln in text.splitlines():
        if re.match(r"^: \S", ln):
            out.append(f"a subtitle with no heading: {ln[:60]}")
        if "PLACEHOLDER" in ln:
            out.append(f"a placeholder left in: {ln[:60]}")
    stands = re.findall(r"^\*As of session (\d+) \(", text, re.M)
    if not got or stands != [str(got[0])]:
        out.append(f"the summary is as of session(s) {stands}, the newest entry is {got[:1]}")
    return out


def test_the_session_log_has_every_session_newest_first():
    assert problems(DOC.read_text(encoding="utf-8")) == []


def test_the_check_sees_a_cut_heading_a_stale_summary_and_a_placeholder():
    text = DOC.read_text(encoding="utf-8")
    second = list(HEADING.finditer(text))[1]
    head = second.group(0)[:-1]  # "### Session N (date): "
    cut = text.replace(head, ": ", 1)
    assert len(problems(cut)) == 2, problems(cut)  # the gap and the orphaned subtitle
    newest = HEADING.search(text).group(1)
    stale = text.replace(f"*As of session {newest} (", f"*As of session {int(newest) - 1} (", 1)
    assert len(problems(stale)) == 1, problems(stale)
    unfinished = text.replace("\n", "\nSTOP_PLACEHOLDER\n", 1)
    assert len(problems(unfinished)) == 1, problems(unfinished)
