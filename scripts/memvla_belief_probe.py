"""Does a belief-conditioned memvla follow its belief? On PutBackBlock demos, in the put-back phase, feed the trunk
each of the four mats as the belief (the stage "one press done") with a token valid bank, and check that the
chunk's mean y action points from the gripper towards the forced mat:

    python scripts/memvla_belief_probe.py CHECKPOINT DEMOS.h5 [OFFSET]

OFFSET (default 6): control steps after the block first rises off the centre pad in the put-back phase (the
decision onset; later, the previous action already carries the direction chosen). Prints one line per demo (the
first 12) and the count of (demo, mat) pairs whose direction follows the forced mat. docs/memvla.md gives its
output for the committed memory arm."""
import json
import sys

import numpy as np
import torch
from dynamem.memvla.checkpoint import load_checkpoint
from dynamem.memvla.model import prepare_batch

torch.set_num_threads(1)
net = load_checkpoint(sys.argv[1])
from dynamem.sim_eval.demos import DemoReader

variants = net.cfg.task_variants
if net.cfg.inject != "belief" or not variants:
    raise SystemExit(f"{sys.argv[1]}: not a belief checkpoint with a variant list (inject={net.cfg.inject!r})")
vid={v:i for i,v in enumerate(variants)}
src = sys.argv[2]
ok=tot=0
with DemoReader(src) as r:
    for di in range(min(len(r), 12)):
        d=r[di]
        if len(d.stage_steps) < 4: continue
        bz=np.asarray(d.obs["privileged/block_pos"])[:,2]; t0=int(d.stage_steps[2])
        cand=[u for u in range(t0, len(bz)) if bz[u] > bz[t0] + 0.02]
        if not cand: continue
        t=cand[0]+int(sys.argv[3] if len(sys.argv)>3 else 6)
        o={k: d.obs[k][t] for k in d.obs}; o["prompt"]=d.instruction
        o["memory/latents"]=np.zeros((32,16,16,16),np.float32); m=np.zeros(32,bool); m[0]=True; o["memory/mask"]=m; o["memory/times"]=np.zeros(32,np.float32)
        b=prepare_batch([o],net.cfg)
        eef=o["observation/state"][:2]; mats=np.asarray(o["privileged/mat_pos"])
        outs=[]
        for mat in range(4):
            key=next(v for v in variants if json.loads(v)[0]==d.instruction and json.loads(v)[2]==mat)
            z=torch.zeros(1,net.cfg.task_classes+net.cfg.stage_classes); z[0,vid[key]]=1; z[0,net.cfg.task_classes+3]=1
            with torch.no_grad():
                a=net(b.image,b.state,b.prompt,b.latents,b.mask,b.times,b.scene,prev_action=b.prev_action,belief=z)["actions"][0]
            outs.append(a[:,1].mean().item())
            want = np.sign(mats[mat,1]-eef[1])
            ok += int(np.sign(outs[-1]) == want or abs(mats[mat,1]-eef[1]) < 0.02); tot += 1
        print(di,t,"y action per forced mat",np.round(outs,2),"mat dy",np.round(mats[:,1]-eef[1],2))
print("direction follows forced mat:", ok, "/", tot)
