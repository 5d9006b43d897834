"""python compare.py A.json B.json: success of each and the paired difference B - A per specification."""
import json
import sys
from t3dp_core.analysis.stats import paired_difference, success_interval
a, b = (json.load(open(p)) for p in sys.argv[1:3])
for name, r in (("A", a), ("B", b)):
    print(name, r["split"], len(r["per_spec"]), "episodes", success_interval(r["per_spec"]), r["outcomes"])
print("B - A", paired_difference(b["per_spec"], a["per_spec"]))
