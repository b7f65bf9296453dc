"""The paper's WOMD settings (GPU scale). Convert the data first (see README, "Real data"):

  python -m jaxplan.data.convert --source womd --input 'WOMD/training_20s/*' --out data/womd/train
  python -m jaxplan.data.convert --source womd --input 'WOMD/validation/*' --out data/womd/val
  python train.py --config configs/womd.py --workdir runs/womd \
      --config.input.train_dir data/womd/train --config.input.val_dir data/womd/val

Every value the paper states (its Table I and Sec. III) is in `PAPER`, and this config sets it,
except for the deviations in `DEVIATIONS` (tests/train/test_paper_configs.py checks exactly
this list):

- train.cost_scale = 1e-3 (paper: L_cost is the planner's cost with lambda_2 = 1): DIPP's
  scaling (1e-3 of the cost); unscaled, the cost was ~2500 and its gradient norm 3e5 on our
  runs, swamping L_pred and L_plan.

The CPU-scale choices of configs/default.py (per-agent denoiser head, the EV scored in L_pred,
no planner gradient into the predicted agents, a DDPM term in the joint stage, coarser
denoiser tokens and memory, the circle-clearance safety term, samples as residuals to CTRV
scored on the integrated states, the joint stage on a schedule of its own with a tenth of the
planner's gradient into the predictor, several noise draws per encoded scene in the DDPM loss)
are all reset here to the paper's.
"""
from configs import default

# The paper's settings, as flattened config keys (Table I; Sec. III for the loss and the model).
PAPER = {
    'data.num_agents': 10, 'eval.num_samples': 10, 'data.history': 20, 'data.future': 50,
    'train.warmup_steps': 2000, 'train.learning_rate': 5e-4,
    'planner.train.step_size': 0.4, 'planner.train.iterations': 2,
    'train.num_epochs': 100.0, 'train.pretrain_epochs': 80.0, 'predictor.dim': 256,
    'batch_size': 512, 'predictor.diffusion_steps': 100,
    'train.loss_weights.prediction': 1.0, 'train.loss_weights.cost': 1.0,
    'train.loss_weights.planning': 1.0, 'train.loss_weights.denoise': 0.0,
    'planner.test.step_size': 0.2, 'planner.test.iterations': 50, 'planner.cvar_delta': 0.1,
    'planner.test.track_best': True,
    'eval.ddim_steps': 20, 'predictor.ddim_steps': 20, 'train.clip_norm': 5.0,
    # Sec. III: L_pred on the surrounding agents; planner gradients into the predicted agents and
    # through the EV's actions; learned cost weights; one joint denoiser (no per-agent head);
    # L_cost the planner's cost itself
    'train.include_ev': False, 'train.include_agents': True,
    'train.planner_grad_to_agents': True, 'train.planner_grad_to_ev': True,
    'train.learn_weights': True, 'predictor.agent_head': False, 'train.cost_scale': 1.0,
    'predictor.memory_stride': 1, 'predictor.steps_per_token': 1,
    # Sec. III: the DDPM x0 loss on the joint future actions themselves (no CTRV anchor, no
    # integrated-state loss, no preconditioning)
    'predictor.anchor': 'none', 'predictor.loss_space': 'actions',
    'predictor.precondition': False,
    # Sec. III: one diffusion step and noise per training sample (the CPU configs: 2 or 4 draws
    # per encoded scene, predictor.noise_draws)
    'predictor.noise_draws': 1,
    # Sec. III (DIPP's safety term): the closest agent ahead in the route's Frenet corridor
    'planner.safety': 'frenet',
    # Sec. III: L_pred regresses one single-step sample onto the log
    'train.joint_samples': 1, 'train.prediction_score': 'l1', 'train.joint_sample_steps': 0,
}
# key -> why this config differs from the paper (also in the docstring above)
DEVIATIONS = {
    'train.cost_scale': "DIPP's 1e-3 scaling of the cost; unscaled it swamps the other losses",
}


def paper_predictor(c):
  """Paper-size predictor: 256 wide, one token per future step, full-rate memory."""
  p = c.predictor
  p.dim = 256
  p.heads = 8
  p.gat_layers = 3
  p.denoiser_layers = 4
  p.ff_mult = 4
  p.memory_stride = 1
  # the paper's 20 DDIM steps at test (the CPU configs: 3, bench/results/sampler_sweep.md)
  p.ddim_steps = 20
  c.eval.ddim_steps = 20
  p.steps_per_token = 1
  p.agent_head = False          # the paper's joint denoiser has no per-agent output head
  p.anchor = 'none'             # x0 is the actions themselves, scored per step
  p.loss_space = 'actions'
  p.precondition = False
  p.noise_draws = 1             # one (diffusion step, noise) per sample in the DDPM loss


def paper_training(c):
  """Batch 512, 100 epochs of which 80 pre-train, Adam, 2000 warm-up steps, lr 5e-4, clip 5,
  loss weights 1/1/1 (no DDPM term in the joint stage), 2 GN iterations at 0.4 in training."""
  c.batch_size = 512
  c.input.read_threads = 8      # a GPU step on 512 samples outpaces one reading thread
  c.input.prefetch_batches = 8
  t = c.train
  t.num_steps = -1
  t.num_epochs = 100.0
  t.pretrain_epochs = 80.0
  t.learning_rate = 5e-4
  t.warmup_steps = 2000
  t.end_lr_factor = 0.0
  t.joint_learning_rate = 0.0   # one warm-up + cosine through both stages
  t.joint_warmup_steps = 0
  t.clip_norm = 5.0
  t.loss_weights.prediction = 1.0
  t.loss_weights.cost = 1.0
  t.loss_weights.planning = 1.0
  t.loss_weights.denoise = 0.0
  t.include_ev = False          # the paper scores the surrounding agents only
  t.include_agents = True
  t.planner_grad_to_agents = True
  t.planner_grad_to_ev = True
  t.planner_grad_scale = 1.0    # the planner's gradient into the predictor in full
  t.joint_samples = 1           # one single-step sample regressed onto the log (Sec. III)
  t.prediction_score = 'l1'
  t.joint_sample_steps = 0
  t.learn_weights = True
  t.log_every = 100
  t.eval_every = 5000
  t.checkpoint_every = 2000
  t.keep_checkpoints = 3
  c.planner.train.iterations = 2
  c.planner.train.step_size = 0.4
  c.planner.safety = 'frenet'   # the paper's corridor (configs/default.py: circles)
  c.eval.batch_size = 64
  c.eval.max_batches = 50
  c.eval.ablations = ('ours', 'dipp', 'il', 'il_prediction', 'ctrv', 'no_init', 'oracle')


def get_config():
  c = default.get_config()
  paper_predictor(c)
  paper_training(c)
  c.input.source = 'shards'
  c.input.train_dir = 'data/womd/train'
  c.input.val_dir = 'data/womd/val'
  return c
