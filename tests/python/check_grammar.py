"""Checks the AGT action grammar written by `arthrocut grammar` with the `lark` package.

Usage: check_grammar.py GRAMMAR_DIR CASES_JSON

CASES_JSON is a list of {"start": rule name, "text": AGT text, "accept": bool}. Every text
is parsed from its start rule with `agt.lark` by two independent Lark parsers (Earley with
the dynamic lexer, as llguidance-style grammars are written for, and LALR(1) with the
contextual lexer), and with the per-state file `agt-aligned-<plane>.lark` (start rule
`start`) for an aligned start. Each verdict must equal "accept". Exit code 0 only when every
verdict agrees; the last line is `check_grammar: N strings, M parsers each, K disagreements`.
"""

import json
import sys
from pathlib import Path

import lark


def main() -> int:
    grammar_dir = Path(sys.argv[1])
    cases = json.loads(Path(sys.argv[2]).read_text())
    starts = sorted({c["start"] for c in cases})
    text = (grammar_dir / "agt.lark").read_text()
    parsers = {
        "earley": lark.Lark(text, parser="earley", lexer="dynamic", start=starts + ["start"]),
        "lalr": lark.Lark(text, parser="lalr", lexer="contextual", start=starts + ["start"]),
    }
    per_state = {}
    for s in starts:
        if s.startswith("root_aligned_"):
            plane = s[len("root_aligned_"):]
            path = grammar_dir / f"agt-aligned-{plane}.lark"
            per_state[s] = lark.Lark(path.read_text(), parser="earley", lexer="dynamic")

    bad = 0
    for c in cases:
        runs = [(name, lambda t, p=p: p.parse(t, start=c["start"])) for name, p in parsers.items()]
        if c["start"] == "root":
            runs.append(("start", lambda t: parsers["earley"].parse(t, start="start")))
        if c["start"] in per_state:
            runs.append(("per-state file", per_state[c["start"]].parse))
        for name, parse in runs:
            try:
                parse(c["text"])
                ok, why = True, ""
            except lark.exceptions.LarkError as e:
                ok, why = False, str(e).splitlines()[0] if str(e) else type(e).__name__
            if ok != c["accept"]:
                bad += 1
                print(
                    f"DISAGREE [{name}] start={c['start']} expected "
                    f"{'accept' if c['accept'] else 'reject'}, lark {'accepted' if ok else 'rejected'}"
                    f": {c['text']!r} {why}"
                )
    print(f"check_grammar: {len(cases)} strings, {len(parsers)}+ parsers each, {bad} disagreements")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
