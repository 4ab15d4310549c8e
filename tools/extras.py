"""Print hivbdm's [all] extras, comma-separated, without those named on the command line.

`make setup` installs ``.[$(python tools/extras.py gige)]`` when the gige plugin's system
packages are missing: every extra that ``all`` lists in pyproject.toml, except gige.
"""

import re
import sys
import tomllib
from pathlib import Path

extras = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())[
    "project"]["optional-dependencies"]
names = []
for req in extras["all"]:                        # "hivbdm[flows,graph,...]"
    m = re.fullmatch(r"\s*hivbdm\s*\[([^\]]*)\]\s*", req)
    if not m:
        sys.exit(f"tools/extras.py: [all] holds {req!r}, not hivbdm[...]")
    names += [n.strip() for n in m.group(1).split(",") if n.strip()]
unknown = sorted(set(names) - set(extras))
if unknown:
    sys.exit(f"tools/extras.py: [all] names unknown extras {unknown}")
print(",".join(n for n in names if n not in sys.argv[1:]))
