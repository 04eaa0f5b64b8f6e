"""PPO probe used to choose DQN vs PPO for the experts (a measurement record, not a recipe).

    python results/experts/ppo_probe.py CartPole-v1 200 500      # env, wall-time cap (s), stop return
    python results/experts/ppo_probe.py LunarLander-v2 330 240

Untuned, one seed: ClipPPOLoss + GAE, 2x64 tanh actor and critic, 16 in-process vectorised envs;
the greedy (argmax) policy is evaluated on 20 episodes every 5 collector batches.
Results (2 shared cores, load average 4-5): see ppo_probe.json.
"""
import sys, time, torch
from torch import nn
torch.set_num_threads(1)
import logging; logging.getLogger("torchrl").setLevel(logging.WARNING)
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.modules import MLP, ProbabilisticActor, ValueOperator
from torch.distributions import Categorical as TorchCat
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.envs.utils import ExplorationType
from torchrl_qvirl.envs.classic_control import make_classic_env, CLASSIC_CONTROL_ENVS
from torchrl_qvirl.experts.classic import evaluate_policy
name = sys.argv[1]; budget_s = float(sys.argv[2]); stop = float(sys.argv[3])
info = CLASSIC_CONTROL_ENVS[name]
N = 16; T = 128 if name == "CartPole-v1" else 256
torch.manual_seed(0)
actor_net = MLP(in_features=info.obs_dim, out_features=info.num_actions, num_cells=[64, 64], activation_class=nn.Tanh)
actor = ProbabilisticActor(TensorDictModule(actor_net, ["observation"], ["logits"]), in_keys=["logits"],
                           distribution_class=TorchCat, return_log_prob=True, default_interaction_type=ExplorationType.RANDOM)
class Greedy(TorchCat):
    @property
    def deterministic_sample(self): return self.logits.argmax(-1)
actor.distribution_class = Greedy
critic = ValueOperator(MLP(in_features=info.obs_dim, out_features=1, num_cells=[64, 64], activation_class=nn.Tanh), in_keys=["observation"])
gamma = 0.99 if name == "CartPole-v1" else 0.999
adv = GAE(gamma=gamma, lmbda=0.95 if name == "CartPole-v1" else 0.98, value_network=critic, average_gae=True)
loss = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.0 if name == "CartPole-v1" else 0.01, critic_coeff=0.5)
opt = torch.optim.Adam(loss.parameters(), lr=3e-4 if name != "CartPole-v1" else 1e-3)
col = Collector(lambda: make_classic_env(name, seed=0, num_envs=N), actor, frames_per_batch=N*T, total_frames=-1, auto_register_policy_transforms=False)
t0 = time.perf_counter(); frames = 0; nb = 0; evals = []
for data in col:
    frames += data.numel(); nb += 1
    for ep in range(4 if name != "CartPole-v1" else 10):
        with torch.no_grad(): adv(data)
        flat = data.reshape(-1)
        for idx in torch.randperm(flat.numel()).split(256 if name == "CartPole-v1" else 512):
            l = loss(flat[idx]); tot = l["loss_objective"] + l["loss_critic"] + l["loss_entropy"]
            opt.zero_grad(); tot.backward(); nn.utils.clip_grad_norm_(loss.parameters(), 0.5); opt.step()
    if nb % (5 if name == "CartPole-v1" else 5) == 0:
        r = evaluate_policy(name, actor, 20, seed=1000)
        el = time.perf_counter() - t0
        evals.append((frames, round(el), round(r["mean_reward"], 1)))
        print(f"frames {frames} t {el:.0f}s greedy eval {r['mean_reward']:.1f}", flush=True)
        if r["mean_reward"] >= stop or el > budget_s: break
col.shutdown()
print("PPO", name, "evals", evals)
