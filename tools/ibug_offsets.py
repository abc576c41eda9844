import json, numpy as np, sys
clips = ['akiyo_cif','bowing_qcif','cap12_400x300','carphone_qcif','claire_qcif','d9_512x480','face5_524x524','foreman_cif','franck_360x288','single_face_640x360']
groups = {'eyes':[36,39,37,38,40,41,42,45,43,44,46,47],'brows':[17,19,21,22,24,26],'nose_sides':[31,35],'nostrils':[32,33,34],'mouth':[48,51,54,57,62,66],'chin':[8]}
res = {}
for c in clips:
    ours = {}
    for l in open(f'/tmp/net/{c}.jsonl'):
        r = json.loads(l)
        if r.get('points'): ours[r['frame']] = r['points']
    D = []
    for i, l in enumerate(open(f'/work/shared/data/landmarks/{c}.ref.jsonl')):
        r = json.loads(l)
        if not r.get('points') or r['frame'] not in ours: continue
        ref = np.array([r['points'][str(k)] for k in range(68)], float)
        o = ours[r['frame']]
        if not all(str(k) in o for k in range(68)): continue
        ob = np.array([o[str(k)] for k in range(68)], float)
        # face frame: from the reference's outer eye corners
        e = ref[45]-ref[36]; d = np.linalg.norm(e); ang = np.arctan2(e[1], e[0])
        R = np.array([[np.cos(ang), np.sin(ang)],[-np.sin(ang), np.cos(ang)]])
        D.append(((ref-ob) @ R.T)/d)
    res[c] = np.array(D)
for k in [17,19,21,22,24,26,31,35,8,36,39,48,54,51,57,62,66,33]:
    row = ' '.join(f'{res[c][:,k,0].mean():+.3f},{res[c][:,k,1].mean():+.3f}' for c in clips)
    print(k, row)
print()
allpts = sorted(set(sum(groups.values(), [])))
def nme(D, off):
    E = np.linalg.norm(D - off[None], axis=2)  # frames x 68
    return {g: E[:, idx].mean() for g, idx in groups.items()} | {'all': E[:, allpts].mean()}
means = {c: res[c].mean(0) for c in clips}
base = {c: nme(res[c], np.zeros((68,2))) for c in clips}
loo = {}
for c in clips:
    off = np.median(np.array([means[o] for o in clips if o != c]), axis=0)
    loo[c] = nme(res[c], off)
full = np.median(np.array([means[o] for o in clips]), axis=0)
for g in list(groups) + ['all']:
    print(f"{g:10s} base {np.mean([base[c][g] for c in clips]):.4f}  loo {np.mean([loo[c][g] for c in clips]):.4f}")
for c in clips: print(c, f"{base[c]['all']:.4f} -> {loo[c]['all']:.4f}")
np.save('/tmp/ibug_offsets.npy', full)
print(repr(np.round(full, 3).tolist()))
