"""Summarise `tools/plan_disagreement.py --true --field height` logs, one line per '####' model block.

    python summarize_probe.py LOG [LOG ...]

Per model: predicted (members' mean) and true sample-mean returns over the states and their ratio; the
lambda-0 first-ranked sequence's predicted and true torso height at the horizon's end; the mean true
return of that sequence; the highest predicted end height over the samples (and how many states exceed 1.55 m).
"""
import re
import sys


def blocks(path):
    """(model header, lines) for each '####' block of a log (the whole log when it has none)."""
    out, name = [], path
    for line in open(path).read().splitlines():
        if line.startswith("####"):
            name = line[4:].strip() or f"{path} (block {len(out) + 1})"
            out.append((name, []))
        elif out:
            out[-1][1].append(line)
        else:
            out.append((name, [line]))
    return out


def summary(lines):
    pred, true, first, end_pred, end_true, highest = [], [], [], [], [], []
    for i, line in enumerate(lines):
        m = re.match(r"step \d+: .*samples: mean return ([\d.]+)", line)
        if not m:
            continue
        scored, height = lines[i + 1], lines[i + 2]
        pred.append(float(m.group(1)))
        true.append(float(re.search(r"true: return ([\d.]+)", scored).group(1)))
        first.append(float(re.search(r"lambda 0: ([\d.]+)", scored).group(1)))
        h = re.search(r"predicted ([\d. /]+), true ([\d. /]+);", height)
        end_pred.append(float(h.group(1).split("/")[-1]))
        end_true.append(float(h.group(2).split("/")[-1]))
        highest.append(float(re.search(r"highest at the end over the samples: predicted ([\d.]+)", height).group(1)))
    ratio = [p / t for p, t in zip(pred, true)]
    return (f"{len(pred)} states: pred {min(pred):.2f}-{max(pred):.2f} true {min(true):.2f}-{max(true):.2f} "
            f"ratio {min(ratio):.1f}-{max(ratio):.1f}; first-ranked torso pred {min(end_pred):.2f}-{max(end_pred):.2f} "
            f"true {min(end_true):.2f}-{max(end_true):.2f}; first-ranked true ret mean {sum(first) / len(first):.2f}; "
            f"highest pred max {max(highest):.2f}, >1.55: {sum(h > 1.55 for h in highest)}")


for path in sys.argv[1:]:
    for name, lines in blocks(path):
        print(name, summary(lines))
