"""python pooled.py A1.json,A2.json,... B1.json,B2.json,... -> A - B pooled over the runs (training seeds), paired per
specification (t3dp_core.analysis.stats: each specification's success over its 3 starts x the seeds, bootstrap
over specifications)."""
import json
import sys

from t3dp_core.analysis.stats import paired_difference, success_interval

def episodes(paths):
    out = []
    for p in paths.split(","):
        out += json.load(open(p))["per_spec"]
    return out

a, b = episodes(sys.argv[1]), episodes(sys.argv[2])
print(json.dumps({"a": success_interval(a), "b": success_interval(b), "a_minus_b": paired_difference(a, b)}, indent=1))
