"""Runs many `nerfrpn` command lines in one process, for tests/test_cli_errors.py.

    python tests/cli_batch.py CASES.json RESULTS.json

CASES.json: ``{id: [arg, ...]}``. Each command line goes through `nerfrpn_jax.cli.main`, the
function ``python -m nerfrpn_jax.cli`` runs, with stdout and stderr captured; an exception that
escapes it is printed as Python would print it (a "Traceback") with status 1, SystemExit gives
its code. RESULTS.json: ``{id: {"status", "stdout", "stderr"}}``. One interpreter for all the
cases saves starting Python and importing jax once per case.
"""

import contextlib
import io
import json
import sys
import traceback


def run_one(argv: list[str]) -> dict:
    from nerfrpn_jax.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            status = main(argv)
        except SystemExit as e:
            status = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except BaseException:
            traceback.print_exc()
            status = 1
    return {"status": status, "stdout": out.getvalue(), "stderr": err.getvalue()}


def main(cases_json: str, results_json: str) -> int:
    with open(cases_json) as f:
        cases = json.load(f)
    results = {case_id: run_one(argv) for case_id, argv in cases.items()}
    with open(results_json, "w") as f:
        json.dump(results, f)
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
