# One-off diagnostic (2026-12-25): the decision-pressure run's DecisionAux decision vs its greedy plans vs the ground truth, scene by scene, on the selection split. Run from the repository root with the training venv.
import sys, json, gzip
sys.path.insert(0, 'tools/train')
import numpy as np, torch
import common
from train import DecisionAux, Examples, BrakeAux
from transformers import Qwen2_5_VLForConditionalGeneration, Qwen2_5_VLProcessor
torch.set_num_threads(2)
md = '/work/data6/run_vpre_d/final'
tok = Qwen2_5_VLProcessor.from_pretrained(md).tokenizer
model = Qwen2_5_VLForConditionalGeneration.from_pretrained(md, dtype=torch.float32, attn_implementation="sdpa").eval()
st = torch.load('/work/data6/run_vpre_d/checkpoint/state.pt', map_location='cpu', weights_only=False)
model.load_state_dict(st['model'])
d = DecisionAux(256); d.load_state_dict(st['daux']); d.eval()
ex = Examples('/work/data6/sft_sel88', tok, 224, tok.convert_tokens_to_ids("<|im_end|>"))
pad = tok.convert_tokens_to_ids("<|endoftext|>")
lg = []
for s in range(0, len(ex), 25):
    idx = list(range(s, min(len(ex), s + 25)))
    b = ex.batch(idx, pad)
    with torch.no_grad():
        o = model(input_ids=b["input_ids"], attention_mask=b["attention_mask"], pixel_values=b["pixel_values"], image_grid_thw=b["image_grid_thw"], output_hidden_states=True)
        lg.append(d.predict(o.hidden_states[-1], b["labels"])[:, 0].numpy())
lg = np.concatenate(lg)
plans = {r['scene_id']: r['plan'] for r in common.read_jsonl('tools/train/runs/scenes-v4-vpre/eval/decision_final_sel_88000_scenes.jsonl.gz')}
tab = {}
for i, it in enumerate(ex.items):
    m = it['meta']; g = common.brakes(m, m['ground_truth'])
    if g is None: continue
    p = common.brakes(m, plans[it['scene_id']])
    h = bool(lg[i] > 0)
    tab[(g, h, p)] = tab.get((g, h, p), 0) + 1
print("(gt brakes, DecisionAux brakes, plan brakes): scenes")
for k in sorted(tab): print(k, tab[k])
n = sum(tab.values())
print("plan agrees with DecisionAux in %.1f %%" % (100 * sum(v for (g, h, p), v in tab.items() if h == p) / n))
