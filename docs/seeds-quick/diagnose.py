"""The figures of docs/seeds-quick/README.md's diagnosis, from a `launcher pipeline --seeds` folder.

Usage: python3 docs/seeds-quick/diagnose.py docs/seeds-quick/before

Per training seed: the DR-MARL stage's KL to the baseline (the learner's `anchor_kl`, from
dr-marl/updates.jsonl), the windows it trained on (the scheduler's `window` lines in
dr-marl/logs/scheduler.log: the mixture's weights, empty for the even demand, and the window's
reward), and from results.csv the evaluation rollouts of groups 1, 6 and 8 that ended with 100
or more vehicles still waiting to enter (gridlocked).
"""
import json, csv, collections, statistics as st, sys, os
root = sys.argv[1]
for seed in sorted(d for d in os.listdir(root) if d.startswith('seed-')):
    d = os.path.join(root, seed)
    print(f'== {seed}')
    # KL to the baseline over the DR-MARL stage
    ups = [json.loads(l) for l in open(f'{d}/dr-marl/updates.jsonl')]
    kl = [u.get('anchor_kl') for u in ups if u.get('anchor_kl') is not None]
    if kl:
        print(f'  KL to baseline: first {kl[0]:.3f}, at 1/2 {kl[len(kl)//2]:.3f}, last5 mean {st.mean(kl[-5:]):.3f}, max {max(kl):.3f}')
    log = f'{d}/dr-marl/logs/scheduler.log'
    ws = [json.loads(l) for l in open(log) if l.startswith('{"event":"window"')] if os.path.exists(log) else []
    if not ws:
        print('  no window lines (a scheduler older than the window line)')
    if ws:
        mix = [w for w in ws if w['weights']]
        mean = [st.mean(w['weights'][k] for w in mix) for k in range(8)]
        print(f'  windows {len(ws)} (even {len(ws)-len(mix)}); mean weights ' + ' '.join(f'{m:.2f}' for m in mean))
        for g in (1, 6):
            ws_g = [w['weights'][g] for w in mix]
            print(f'  group {g}: weight >= 0.5 in {sum(x >= 0.5 for x in ws_g)} windows, >= 0.33 in {sum(x >= 0.33 for x in ws_g)}, max {max(ws_g):.2f}')
        print(f'  window reward: mean {st.mean(w["reward_s"] for w in ws):.0f}, max {max(w["reward_s"] for w in ws):.0f}; windows with entry waiting > 0: {sum(w["entry_waiting_s"] > 0 for w in ws)}')
    rows = list(csv.DictReader(open(f'{d}/results.csv')))
    for g in ('1', '6', '8'):
        parts = []
        for c in ('max-pressure', 'marl', 'dr-marl-tuned', 'dr-marl'):
            r = [x for x in rows if x['group'] == g and x['controller'] == c]
            if not r: continue
            q = [float(x['mean_queue']) for x in r]
            gl = sum(int(x['backlog']) >= 100 for x in r)
            parts.append(f'{c} {st.mean(q):.1f} ({gl}/{len(r)} gridlocked)')
        print(f'  group {g}: ' + '; '.join(parts))
