"""Parses a folding instruction into task ids and prints the result as JSON.

    python -m experiments.parse_instruction "fold the left sleeve, then the right one" \
        [--category short-sleeve] [--complete]

Exit status: 0 with JSON on stdout; 2 with a one-line message on stderr when the
instruction is refused (no match, contradiction) or an argument is bad.
"""

from __future__ import annotations

import argparse
import json
import sys


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("text", help="the instruction")
    parser.add_argument("--category", default=None,
                        help="observed garment category: no-sleeve, short-sleeve, "
                             "long-sleeve or pants")
    parser.add_argument("--complete", action="store_true",
                        help="append the category's remaining default stages")
    args = parser.parse_args(argv)

    from mfjax.language import InstructionError, complete_plan, match_instruction
    try:
        result = match_instruction(args.text, category=args.category)
    except InstructionError as e:
        print(f"refused: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = result.to_json()
    if args.complete:
        out["plan"] = complete_plan(result.task_ids, result.category)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
