"""Summarise `tools/plan_disagreement.py --true --field height` logs: one line per log (or per '####' model block, when split).

    python summarize_probe.py LOG [LOG ...]

Per log: predicted (members' mean) and true sample-mean returns over the states and their ratio; the
lambda-0 first-ranked sequence's predicted and true torso height at the horizon's end; the mean true
return of that sequence; the highest predicted end height over the samples (and how many states exceed 1.55 m).
"""
import re,sys
for f in sys.argv[1:]:
    L=open(f).read().splitlines()
    pm=[];tm=[];ph=[];th=[];fr=[];hi=[]
    for i,l in enumerate(L):
        m=re.match(r'step \d+: .*samples: mean return ([\d.]+)',l)
        if m:
            pm.append(float(m.group(1)))
            t=L[i+1]; tm.append(float(re.search(r'true: return ([\d.]+)',t).group(1)))
            fr.append(float(re.search(r'lambda 0: ([\d.]+)',t).group(1)))
            h=L[i+2]; a=re.search(r'predicted ([\d. /]+), true ([\d. /]+);',h)
            ph.append(float(a.group(1).split('/')[-1])); th.append(float(a.group(2).split('/')[-1]))
            b=re.search(r'highest at the end over the samples: predicted ([\d.]+), true ([\d.]+)',h); hi.append((float(b.group(1)),float(b.group(2))))
    r=[p/t for p,t in zip(pm,tm)]
    print(f, len(pm), 'pred %.2f-%.2f true %.2f-%.2f ratio %.1f-%.1f'%(min(pm),max(pm),min(tm),max(tm),min(r),max(r)),
      'first-ranked torso pred %.2f-%.2f true %.2f-%.2f'%(min(ph),max(ph),min(th),max(th)), 'first-ranked true ret mean %.2f'%(sum(fr)/len(fr)),
      'highest pred max %.2f, >1.55: %d'%(max(h[0] for h in hi), sum(h[0]>1.55 for h in hi)))
