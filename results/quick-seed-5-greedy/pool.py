"""The greedy-proposal runs at seeds 5 and 7 pooled: per planner, the mean of the 128 paired
differences (greedy data minus the sampled data's record, same seeded episodes) with a
percentile bootstrap over the pairs (10 000 resamples, seed 0). Run from the repository root:
python3 results/quick-seed-5-greedy/pool.py"""
import json, random, sys
def load(path, planner):
    for name, eps in json.load(open(path)):
        if name == planner:
            return {e['seed']: e for e in eps}
    raise SystemExit(f"{planner} not in {path}")
def pooled(specs, metric):
    d = []
    for a, b, planner, bplanner in specs:
        A, B = load(a + "/episodes.json", planner), load(b + "/episodes.json", bplanner)
        assert A.keys() == B.keys()
        for s in A:
            f = (lambda e: e['len']) if metric == 'len' else (lambda e: float(e['crashed']))
            d.append(f(A[s]) - f(B[s]))
    rng = random.Random(0)
    n = len(d)
    means = sorted(sum(d[rng.randrange(n)] for _ in range(n)) / n for _ in range(10000))
    return sum(d) / n, means[249], means[9749], n
for planner, base5, base7 in [("continuous", "quick-seed-5", "quick-seed-7"), ("adaptive(eps=0.1)", "quick-seed-5", "quick-seed-7"),
                              ("no-replan", "quick-seed-5", "quick-seed-7"), ("bc", "quick-seed-5-candidates", "quick-seed-7"),
                              ("continuous(n=4, vote)", "quick-seed-5-vote", "quick-seed-7-vote")]:
    specs = [("results/quick-seed-5-greedy", "results/" + base5, planner, planner), ("results/quick-seed-7-greedy", "results/" + base7, planner, planner)]
    m, lo, hi, n = pooled(specs, 'len')
    cm, clo, chi, _ = pooled(specs, 'crash')
    print(f"{planner}: length {m:+.1f} [{lo:+.1f}, {hi:+.1f}], collision {cm:+.3f} [{clo:+.3f}, {chi:+.3f}] over {n}")
