"""The step timings of the code before the fast continuous step (commit 6819188), by the same method
as benchmarks/train_speed.py (update loop after warm-up, one thread, K = 1), for ratios measured in
one run:

    git worktree add /tmp/base 6819188 && ln -s $PWD/.venv /tmp/base/.venv && cp -r demos /tmp/base/ 2>/dev/null
    (cd /tmp/base && PYTHONPATH=/tmp/base .venv/bin/python $OLDPWD/benchmarks/train_speed_baseline.py)
"""
import sys, time, torch
from pathlib import Path
from omegaconf import OmegaConf
ROOT = Path.cwd(); sys.path.insert(0, str(ROOT / "recipes"))
torch.set_num_threads(1)
from torchrl_qvirl.data import QVIRLReplay, load_demonstrations, sample_trajectories
from torchrl_qvirl.trainers.offline import OfflineConfig, make_offline_loss
from torchrl_qvirl.trainers.online import sum_losses
def timeit(loss, sample, n, warm=3):
    opt = torch.optim.Adam(loss.parameters(), lr=1e-3, weight_decay=1e-3)
    def up():
        out = loss(sample()); opt.zero_grad(set_to_none=True); sum_losses(out).backward(); opt.step()
    for _ in range(warm): up()
    c, w = time.process_time(), time.perf_counter()
    for _ in range(n): up()
    return n / (time.perf_counter() - w), 1000 * (time.process_time() - c) / n
torch.manual_seed(0)
demos = sample_trajectories(load_demonstrations(ROOT / "demos/CartPole-v1"), 1, seed=0)
loss = make_offline_loss("qvirl", 4, 2, OfflineConfig(), demos.batch_size[0]); rb = QVIRLReplay(demos, batch_size=64, seed=0)
print("BASE qvirl/threads=1 %.1f it/s %.2f CPU ms/it" % timeit(loss, rb.sample, 300))
from safety_utils import make_qvirl
from torchrl_qvirl.envs.safety import make_safety_env
cfg = OmegaConf.load(ROOT / "recipes/config/safety_online.yaml")
d = load_demonstrations(ROOT / "demos" / cfg.env.name)
loss, replay, _ = make_qvirl(cfg, make_safety_env(cfg.env.name).action_spec, d)[:3]
online = d[:5000].clone(); online["action"] = (online["action"] + 0.3 * torch.randn_like(online["action"])).clamp(-1, 1)
replay.extend_online(online.exclude("traj_id", "step"))
print("BASE qvirl_safety/threads=1 %.1f it/s %.2f CPU ms/it" % timeit(loss, replay.sample, 30))
