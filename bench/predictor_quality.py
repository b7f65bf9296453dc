"""What makes the predictor good: one training run per lever, measured on the held-out split
against constant velocity and against the true distribution of the future (synthetic data):

  python bench/predictor_quality.py [--size default|synthetic] [--levers base,lr2e-3,...]
                                    [--seeds 0,1,2] [--out bench/results/predictor_quality.md]

A lever is a set of config overrides on the size's config (configs/default.py or
configs/synthetic.py). Pre-training levers train the predictor alone (num_steps =
pretrain_steps); the 'joint*' levers run the config's joint stage after it, so the table shows
what the joint stage does to the samples. Every run sits in runs/predictor_quality/<size>/
under a name with its config hash and is reused by a later call with the same config. Rows:
minADE / minFDE on every held-out window (as in validation), and on the first window of
`eval.true_draw_scenes` held-out scenes against `eval.true_draws` true re-draws of the future:
coverage, precision, diversity ratio and energy score (jaxplan.eval.distribution). Reference
rows: CTRV, one true re-draw and the best of M true re-draws as predictions of the logged
future (the floor no predictor can beat).
"""
import argparse
import csv
import json
import os
import shutil
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from bench.common import (across_seeds, checkpoint_step, config_hash, fmt, header,  # noqa: E402
                          logged_minutes, table, write)
from bench.true_distribution import _rows, _scored  # noqa: E402
from configs import default as default_config, synthetic as synthetic_config  # noqa: E402
from jaxplan.data import pipeline, redraws as redraws_lib  # noqa: E402
from jaxplan.data.synthetic import source_digest  # noqa: E402
from jaxplan.eval import baselines, metrics as M  # noqa: E402
from jaxplan.eval.distribution import PREFIX  # noqa: E402
from jaxplan.train.loop import (LEGACY_DEFAULTS, SAMPLING_KEYS, make_validation,  # noqa: E402
                               train_and_evaluate)

# name -> (what it changes, overrides; a callable value maps the base config's value). The
# overrides apply to the size's config as it is now: since 2026-12-22 configs/synthetic.py is
# itself the relative-pose encoder, agent frame and 3000 + 1000 steps, so `joint` on --size
# full is what joint_relative_af_long was before (the descriptions below say what each was
# measured on), and the old configs/synthetic.py is the lever `joint_graph_ev`.
# configs/synthetic.py's batch until 2026-12-22 (later): the levers that name a config of that
# time keep it
B32 = {'batch_size': 32, 'train.warmup_steps': 100}
# its training pool until 2026-12-23: the batch-16 levers measured on it keep it
S500 = {'input.train_scenes': 500}
# the joint-stage levers on joint_pre11k's pre-training (`pretrain_of`: they start from its
# checkpoint at step 11000)
PRE11K = {'joint': True, 'pretrain_of': 'joint_pre11k', 'train.pretrain_steps': 11000,
          'train.num_steps': 13000}
LEVERS = {
    'base': ('the config as is (pre-training only)', {}),
    'agent_frame': ('x0 in each agent\'s own frame (predictor.residual_frame), pre-training only',
                    {'predictor.residual_frame': 'agent'}),
    'relative': ('the relative-pose encoder (predictor.encoder graph_relative: agent-agent and '
                 'agent-lane keys seen from the querying agent\'s pose), pre-training only',
                 {'predictor.encoder': 'graph_relative'}),
    'relative_agent_frame': ('the relative-pose encoder and x0 in each agent\'s own frame, '
                             'pre-training only', {'predictor.encoder': 'graph_relative',
                                                   'predictor.residual_frame': 'agent'}),
    'relative_af_long': ('the relative-pose encoder and x0 in each agent\'s own frame, '
                         'pre-training 2x longer (pre-training only)',
                         {'predictor.encoder': 'graph_relative',
                          'predictor.residual_frame': 'agent',
                          'train.pretrain_steps': lambda v: 2 * v}),
    'joint_relative': ('the relative-pose encoder (predictor.encoder graph_relative), then the '
                       'config\'s joint stage', {'joint': True,
                                                 'predictor.encoder': 'graph_relative'}),
    'joint_relative_af_long': ('the relative-pose encoder and x0 in each agent\'s own frame, '
                               'pre-training 1.5x as long as the old config\'s (3000 + 1000 '
                               'instead of 2000 + 1000; configs/synthetic.py from 2026-12-22 '
                               'until the faster encoder), then the joint stage',
                               {'joint': True, 'predictor.encoder': 'graph_relative',
                                'predictor.residual_frame': 'agent',
                                'train.pretrain_steps': 3000, 'train.num_steps': 4000, **B32}),
    'joint_graph_ev': ('configs/synthetic.py as it was until 2026-12-22: the graph encoder, x0 in '
                       'the EV frame, 2000 + 1000 steps',
                       {'joint': True, 'predictor.encoder': 'graph', 'predictor.residual_frame': 'ev',
                        'train.pretrain_steps': 2000, 'train.num_steps': 3000, **B32}),
    'joint_relative_af_long2x': ('the relative-pose encoder and x0 in each agent\'s own frame, '
                                 '4000 + 1000 steps at batch 32 (2x the old config\'s 2000 '
                                 'pre-training steps; configs/synthetic.py from 2026-12-22, later, '
                                 'until batch 16), then the joint stage',
                                 {'joint': True, 'predictor.encoder': 'graph_relative',
                                  'predictor.residual_frame': 'agent',
                                  'train.pretrain_steps': 4000, 'train.num_steps': 5000, **B32}),
    'joint_map_first': ('the agent-lane attention before the agent-agent one (predictor.encoder '
                        'relative_map_first: agents meet each other map-aware), then the '
                        'config\'s joint stage', {'joint': True,
                                                 'predictor.encoder': 'relative_map_first'}),
    'joint_occupancy': ('relative_map_first, and before it each lane node attends to the agents '
                        '(predictor.encoder relative_occupancy: lanes carry their traffic), then '
                        'the config\'s joint stage', {'joint': True,
                                                     'predictor.encoder': 'relative_occupancy'}),
    'joint_conflict': ('CONFLICT edges in the lane graph between nodes of lanes that cross or '
                       'merge within 3 m (data.conflict_distance, predictor.lane_edge_types 6: '
                       'where vehicles yield to each other, read from the map\'s geometry), then '
                       'the config\'s joint stage',
                       {'joint': True, 'data.conflict_distance': 3.0,
                        'predictor.lane_edge_types': 6}),
    'joint_b16': ('configs/synthetic.py at batch 16 with twice the steps (8000 + 2000, warm-up '
                  '200): the same windows seen, twice the optimiser updates (the fit is '
                  'step-limited: does it want updates or samples?); the config itself since '
                  '2026-12-22, later',
                  {'joint': True, 'batch_size': 16, 'train.pretrain_steps': 8000,
                   'train.num_steps': 10000, 'train.warmup_steps': 200, **S500}),
    'joint_b16_j32': ('joint_b16\'s pre-training (batch 16, 8000 steps, warm-up 200), then the '
                      'config\'s joint stage at batch 32 (train.joint_batch_size: 1000 steps of '
                      'two pipeline batches; joint_b16\'s 2000 steps at 16 lost its minFDE gain)',
                      {'joint': True, 'batch_size': 16, 'train.pretrain_steps': 8000,
                       'train.num_steps': 9000, 'train.warmup_steps': 200,
                       'train.joint_batch_size': 32, **S500}),
    'joint_ema': ('configs/synthetic.py (batch 16, 8000 + 2000) evaluated with a moving average '
                  'of the weights (train.ema_decay 0.999: about the last 1000 steps); measured '
                  'before only on configs/default.py\'s 600 steps, where it cannot average much',
                  {'joint': True, 'train.ema_decay': 0.999, **S500}),
    'joint_cfg': ('configs/synthetic.py trained for classifier-free guidance: 10 % of the '
                  'scenes\' DDPM loss without the scene (predictor.cond_dropout 0.1); validated '
                  'unguided, guided by bench/sampler_sweep.py (predictor.guidance)',
                  {'joint': True, 'predictor.cond_dropout': 0.1, **S500}),
    'joint_pre5000_joint500': ('configs/synthetic.py (from 2026-12-22, later) with 1000 more '
                               'pre-training steps and half the joint stage, in about the same '
                               'time (a joint step costs 1.2x a pre-training one, and its 1000 '
                               'steps left minADE where pre-training did): 5000 + 500',
                               {'joint': True, 'train.pretrain_steps': 5000,
                                'train.num_steps': 5500, **B32}),
    'joint_relative_af_long_lr2e-3': ('joint_relative_af_long at peak learning rate x2',
                                      {'joint': True, 'predictor.encoder': 'graph_relative',
                                       'predictor.residual_frame': 'agent',
                                       'train.pretrain_steps': 3000, 'train.num_steps': 4000,
                                       'train.learning_rate': lambda v: 2 * v, **B32}),
    'joint_agent_frame': ('x0 in each agent\'s own frame (predictor.residual_frame), then the '
                          'config\'s joint stage', {'joint': True,
                                                    'predictor.residual_frame': 'agent'}),
    'noise4': ('4 noise draws per encoded scene in the DDPM loss (predictor.noise_draws), '
               'pre-training only', {'predictor.noise_draws': 4}),
    'relative_af_noise4': ('the relative-pose encoder, x0 in each agent\'s own frame and 4 noise '
                           'draws per encoded scene, pre-training only',
                           {'predictor.encoder': 'graph_relative',
                            'predictor.residual_frame': 'agent', 'predictor.noise_draws': 4}),
    'input_scale': ('the encoder\'s input positions / 20 m and velocities / 10 m/s '
                    '(predictor.input_scale), pre-training only',
                    {'predictor.input_scale': (20.0, 10.0)}),
    'relative_af_input_scale': ('the relative-pose encoder, x0 in each agent\'s own frame and the '
                                'encoder\'s inputs / (20 m, 10 m/s), pre-training only',
                                {'predictor.encoder': 'graph_relative',
                                 'predictor.residual_frame': 'agent',
                                 'predictor.input_scale': (20.0, 10.0)}),
    'joint_input_scale': ('the encoder\'s inputs / (20 m, 10 m/s) (predictor.input_scale), then '
                          'the config\'s joint stage',
                          {'joint': True, 'predictor.input_scale': (20.0, 10.0)}),
    'joint_relative_af_input_scale': ('the relative-pose encoder, x0 in each agent\'s own frame '
                                      'and the encoder\'s inputs / (20 m, 10 m/s), then the '
                                      'config\'s joint stage',
                                      {'joint': True, 'predictor.encoder': 'graph_relative',
                                       'predictor.residual_frame': 'agent',
                                       'predictor.input_scale': (20.0, 10.0)}),
    'mean_head': ('a per-agent regression head for x0\'s conditional mean, the diffusion over '
                  'the residual to it (predictor.mean_head), pre-training only',
                  {'predictor.mean_head': True}),
    'relative_af_mean_head': ('the relative-pose encoder, x0 in each agent\'s own frame and the '
                              'mean head, pre-training only',
                              {'predictor.encoder': 'graph_relative',
                               'predictor.residual_frame': 'agent', 'predictor.mean_head': True}),
    'joint_relative_af_mean_head': ('the relative-pose encoder, x0 in each agent\'s own frame and '
                                    'the mean head, then the config\'s joint stage',
                                    {'joint': True, 'predictor.encoder': 'graph_relative',
                                     'predictor.residual_frame': 'agent',
                                     'predictor.mean_head': True}),
    'relative_af_lr2e-3': ('the relative-pose encoder and x0 in each agent\'s own frame at peak '
                           'learning rate x2, pre-training only',
                           {'predictor.encoder': 'graph_relative',
                            'predictor.residual_frame': 'agent',
                            'train.learning_rate': lambda v: 2 * v}),
    'joint_relative_af_noise4': ('the relative-pose encoder, x0 in each agent\'s own frame and 4 '
                                 'noise draws per encoded scene, then the config\'s joint stage',
                                 {'joint': True, 'predictor.encoder': 'graph_relative',
                                  'predictor.residual_frame': 'agent',
                                  'predictor.noise_draws': 4}),
    'lr2e-3': ('peak learning rate x2', {'train.learning_rate': lambda v: 2 * v}),
    'lr5e-4': ('peak learning rate / 2', {'train.learning_rate': lambda v: v / 2}),
    'long': ('pre-training 2x longer', {'train.pretrain_steps': lambda v: 2 * v}),
    'long4': ('pre-training 4x longer', {'train.pretrain_steps': lambda v: 4 * v}),
    'relative_af_long4': ('the relative-pose encoder and x0 in each agent\'s own frame, '
                          'pre-training 4x longer (pre-training only)',
                          {'predictor.encoder': 'graph_relative',
                           'predictor.residual_frame': 'agent',
                           'train.pretrain_steps': lambda v: 4 * v}),
    'long_lr2e-3': ('pre-training 2x longer at peak learning rate x2',
                    {'train.pretrain_steps': lambda v: 2 * v,
                     'train.learning_rate': lambda v: 2 * v}),
    'data2x': ('2x training scenes', {'input.train_scenes': lambda v: 2 * v}),
    'no_agent_head': ('no per-agent output path (the paper\'s denoiser)',
                      {'predictor.agent_head': False}),
    'token1': ('one future step per denoiser token (the paper\'s layout)',
               {'predictor.steps_per_token': 1}),
    'wide': ('embedding width x2', {'predictor.dim': lambda v: 2 * v}),
    'anchor_ctrv': ('samples as residuals to each agent\'s CTRV future (predictor.anchor)',
                    {'predictor.anchor': 'ctrv'}),
    'anchor_ctrv_long_lr2e-3': ('CTRV anchor, pre-training 2x longer at peak learning rate x2',
                                {'predictor.anchor': 'ctrv',
                                 'train.pretrain_steps': lambda v: 2 * v,
                                 'train.learning_rate': lambda v: 2 * v}),
    'state_loss': ('DDPM loss on the integrated states (predictor.loss_space)',
                   {'predictor.loss_space': 'states'}),
    'anchor_ctrv_state_loss': ('CTRV anchor and the DDPM loss on the integrated states',
                               {'predictor.anchor': 'ctrv', 'predictor.loss_space': 'states'}),
    'precond': ('EDM preconditioning of the denoiser, sigma_data 0.4 (predictor.precondition)',
                {'predictor.precondition': True, 'predictor.sigma_data': 0.4}),
    'anchor_ctrv_precond': ('CTRV anchor and EDM preconditioning, sigma_data 0.25',
                            {'predictor.anchor': 'ctrv', 'predictor.precondition': True,
                             'predictor.sigma_data': 0.25}),
    'anchor_ctrv_state_loss_long_lr2e-3': (
        'CTRV anchor, state loss, pre-training 2x longer at peak learning rate x2',
        {'predictor.anchor': 'ctrv', 'predictor.loss_space': 'states',
         'train.pretrain_steps': lambda v: 2 * v, 'train.learning_rate': lambda v: 2 * v}),
    'anchor_ctrv_state_precond_long_lr2e-3': (
        'CTRV anchor, state loss, preconditioning (sigma_data 0.25), pre-training 2x longer at '
        'peak learning rate x2',
        {'predictor.anchor': 'ctrv', 'predictor.loss_space': 'states',
         'predictor.precondition': True, 'predictor.sigma_data': 0.25,
         'train.pretrain_steps': lambda v: 2 * v, 'train.learning_rate': lambda v: 2 * v}),
    'anchor_ctrv_state_unit_long_lr2e-3': (
        'CTRV anchor, state loss, action_scale = the residuals\' std (unit-variance x0), '
        'pre-training 2x longer at peak learning rate x2',
        {'predictor.anchor': 'ctrv', 'predictor.loss_space': 'states',
         'predictor.residual_frame': 'ev',       # per-axis scales: the EV frame (as measured)
         'predictor.action_scale': (0.17, 0.14, 0.02, 0.07, 0.065),
         'train.pretrain_steps': lambda v: 2 * v, 'train.learning_rate': lambda v: 2 * v}),
    'ema': ('evaluate a moving average of the weights (decay 0.999)',
            {'train.ema_decay': 0.999}),
    'joint': ('pre-training, then the config\'s joint stage (the paper\'s L_pred, the DDPM '
              'term kept: train.loss_weights.denoise)',
              {'joint': True}),
    'joint_data4x': ('4x training scenes (2000 instead of 500), then the config\'s joint '
                     'stage; configs/synthetic.py itself since 2026-12-23',
                     {'joint': True, 'input.train_scenes': 2000}),
    'joint_data4x_ema': ('4x training scenes and the weights\' moving average (train.ema_decay '
                         '0.999), then the config\'s joint stage: the two levers of seed 0 '
                         '(2026-12-23) together',
                         {'joint': True, 'input.train_scenes': 2000,
                          'train.ema_decay': 0.999}),
    'joint_data8x': ('8x training scenes (4000), then the config\'s joint stage: does the '
                     'gain of 4x (seed 0, 2026-12-23) go on?',
                     {'joint': True, 'input.train_scenes': 4000}),
    'joint_pre10k': ('2000 more pre-training steps (10000 + 2000): with 2000 training scenes '
                     'the model no longer memorises its windows, does it now want updates? '
                     '(about 1.2x the training time, within the 30 minutes)',
                     {'joint': True, 'train.pretrain_steps': 10000, 'train.num_steps': 12000}),
    'joint_2x': ('twice the steps (16000 + 4000), then the config\'s joint stage: not a '
                 'candidate (about 2x the 30 minutes), a scaling point: what do updates buy '
                 'beyond the cap? (2026-12-23)',
                 {'joint': True, 'train.pretrain_steps': 16000, 'train.num_steps': 20000}),
    'joint_b8': ('configs/synthetic.py at batch 8 with twice the steps (16000 + 4000, warm-up '
                 '400): the step\'s cost is linear in the batch, so the same windows in the same '
                 'time with twice the updates, the lever batch 32 -> 16 was (2026-12-23)',
                 {'joint': True, 'batch_size': 8, 'train.pretrain_steps': 16000,
                  'train.num_steps': 20000, 'train.warmup_steps': 400}),
    'joint_pre12k': ('4000 more pre-training steps (12000 + 2000): what the faster relative '
                     'attention (f8f3d45, the same function) lets the 30 minutes hold '
                     '(2026-12-23)',
                     {'joint': True, 'train.pretrain_steps': 12000, 'train.num_steps': 14000}),
    'joint_pre11k': ('3000 more pre-training steps (11000 + 2000), the config\'s joint stage: '
                     'what fits the 30 minutes at the faster step; the shared pre-training of '
                     'the joint-stage levers below (2026-12-24)',
                     {'joint': True, 'train.pretrain_steps': 11000, 'train.num_steps': 13000}),
    'joint_pre11k_nopred': ('joint_pre11k\'s joint stage without L_pred (loss_weights.prediction '
                            '0; the planner\'s losses still reach the predictor through the EV): '
                            'is the paper\'s single-step regression what takes a better '
                            'pre-training back? (2026-12-24)',
                            {**PRE11K, 'train.loss_weights.prediction': 0.0}),
    'joint_pre11k_jlr3e-4': ('joint_pre11k with the joint stage on its own schedule: warm-up over '
                             '100 steps to 3e-4, then a cosine to 5 % (train.joint_learning_rate; '
                             'the one cosine has it at 1.1e-4 -> 5e-5): is it too low for the '
                             'DDPM term to go on learning? (2026-12-24)',
                             {**PRE11K, 'train.joint_learning_rate': 3e-4,
                              'train.joint_warmup_steps': 100}),
    'joint_pre11k_noplangrad': ('joint_pre11k\'s joint stage with no planner gradient into the '
                                'predictor (train.planner_grad_to_ev False; the planner\'s '
                                'losses train the control MLP and the cost weights only): the '
                                'joint losses\' gradient is 40-200 against the pre-training\'s '
                                '0.9, clipped to 5 (2026-12-24)',
                                {**PRE11K, 'train.planner_grad_to_ev': False}),
    'joint_pre11k_jlr3e-4_noplangrad': ('joint_pre11k_jlr3e-4 and joint_pre11k_noplangrad together: '
                                        'the joint stage on its own schedule (3e-4) with no '
                                        'planner gradient into the predictor (2026-12-24)',
                                        {**PRE11K, 'train.joint_learning_rate': 3e-4,
                                         'train.joint_warmup_steps': 100,
                                         'train.planner_grad_to_ev': False}),
    'joint_pre11k_jlr3e-4_pg0.1': ('joint_pre11k_jlr3e-4 with the planner\'s gradient into the '
                                   'predictor at a tenth (train.planner_grad_scale 0.1): the '
                                   'plan\'s imitation from that gradient at less cost to the '
                                   'predictor? (2026-12-24)',
                                   {**PRE11K, 'train.joint_learning_rate': 3e-4,
                                    'train.joint_warmup_steps': 100,
                                    'train.planner_grad_scale': 0.1}),
    'joint_wide': ('predictor width 96 instead of 64 (dim; 4 heads of 24), then the config\'s '
                   'joint stage: the capacity lever', {'joint': True, 'predictor.dim': 96}),
    'joint_deep4': ('4 denoiser layers instead of 2 (predictor.denoiser_layers), then the '
                    'config\'s joint stage: capacity where it is cheap (the denoiser is a small '
                    'part of a step: 1.0x pre-training, 1.1x joint; 2026-12-23)',
                    {'joint': True, 'predictor.denoiser_layers': 4}),
    'joint_mem1': ('the denoiser\'s memory at every history step instead of every 4th '
                   '(predictor.memory_stride 1, the paper\'s), then the config\'s joint stage: '
                   'finer timing of the past for starting and stopping agents (2026-12-23)',
                   {'joint': True, 'predictor.memory_stride': 1}),
    'joint_margin2': ('the circles term at 2 m of clearance beyond contact instead of 1 '
                      '(planner.circle_margin), then the config\'s joint stage: a run for '
                      'planner_safety.py --circle_margin 2.0', {'joint': True,
                                                                'planner.circle_margin': 2.0}),
    'skip': ('the skip connection x0_hat = c_skip(k) x_k + F (predictor.skip_connection, '
             'sigma_data 0.25), pre-training only',
             {'predictor.skip_connection': True, 'predictor.sigma_data': 0.25}),
    'min_snr': ('min-SNR-5 weighting of the diffusion steps in the DDPM loss '
                '(predictor.loss_weighting), pre-training only',
                {'predictor.loss_weighting': 'min_snr'}),
    'joint_min_snr': ('min-SNR-5 weighting of the diffusion steps in the DDPM loss '
                      '(predictor.loss_weighting), then the config\'s joint stage',
                      {'joint': True, 'predictor.loss_weighting': 'min_snr'}),
    'states': ('diffusion over the CTRV-relative future states, actions by differencing '
               '(predictor.sample_space), pre-training only', {'predictor.sample_space': 'states'}),
    'states_flat': ('diffusion over the CTRV-relative states with a flat scale (6 m, 0.5 rad, '
                    '2.5 m/s at every step: predictor.state_scale_power 0), pre-training only',
                    {'predictor.sample_space': 'states', 'predictor.state_scale_power': 0.0}),
    'joint_states_flat': ('diffusion over the CTRV-relative states with a flat scale '
                          '(predictor.sample_space, state_scale_power 0), then the config\'s '
                          'joint stage', {'joint': True, 'predictor.sample_space': 'states',
                                          'predictor.state_scale_power': 0.0}),
    'joint_states_flat_dn10': ('the states (flat scale) with the joint stage\'s DDPM term at '
                               'weight 10 instead of 1 (train.loss_weights.denoise: the state '
                               'loss is ~4x smaller than the action one)',
                               {'joint': True, 'predictor.sample_space': 'states',
                                'predictor.state_scale_power': 0.0,
                                'train.loss_weights.denoise': 10.0}),
    'joint_states_flat_noev': ('the states (flat scale), the joint stage without planner '
                               'gradients into the predictor through the EV\'s actions '
                               '(train.planner_grad_to_ev False)',
                               {'joint': True, 'predictor.sample_space': 'states',
                                'predictor.state_scale_power': 0.0,
                                'train.planner_grad_to_ev': False}),
    'joint_states_flat_energy': ('the states (flat scale), the joint stage scoring 4 '
                                 'single-step samples by the energy score (train.'
                                 'prediction_score), the planner against all 4',
                                 {'joint': True, 'predictor.sample_space': 'states',
                                  'predictor.state_scale_power': 0.0, 'train.joint_samples': 4,
                                  'train.prediction_score': 'energy'}),
    'joint_states': ('diffusion over the CTRV-relative future states (predictor.sample_space), '
                     'then the config\'s joint stage', {'joint': True,
                                                       'predictor.sample_space': 'states'}),
    'factorized': ('the factorized denoiser: one token per agent and 2 steps, time and agent '
                   'attention alternating (predictor.denoiser), pre-training only',
                   {'predictor.denoiser': 'factorized', 'predictor.agent_head': False}),
    'factorized_g5': ('the factorized denoiser with 5 steps per token (its cost at 2: 2.3x a '
                      'pre-training step), pre-training only',
                      {'predictor.denoiser': 'factorized', 'predictor.agent_head': False,
                       'predictor.steps_per_token': 5}),
    'joint_factorized': ('the factorized denoiser (predictor.denoiser), then the config\'s '
                         'joint stage', {'joint': True, 'predictor.denoiser': 'factorized',
                                         'predictor.agent_head': False}),
    'joint_factorized_g5': ('the factorized denoiser with 5 steps per token (one token per agent '
                            'and 5 steps, time and agent attention alternating), then the '
                            'config\'s joint stage: on configs/default.py it calibrated the '
                            'spread (2026-12-18); on the 2000-scene config? (2026-12-23)',
                            {'joint': True, 'predictor.denoiser': 'factorized',
                             'predictor.agent_head': False, 'predictor.steps_per_token': 5}),
    'joint_half': ('pre-training 3/4 as long, the joint stage filling the same total steps '
                   '(configs/synthetic.py: 1500 + 1500 instead of 2000 + 1000)',
                   {'joint': True, 'train.pretrain_steps': lambda v: v * 3 // 4}),
    'joint_energy': ('joint stage scoring 4 single-step samples by the energy score, the '
                     'planner against all 4 with CVaR', {'joint': True,
                                                         'train.joint_samples': 4,
                                                         'train.prediction_score': 'energy'}),
    'joint_energy_ddim4': ('joint stage scoring 4 samples drawn by 4 DDIM steps (through '
                           'the chain) by the energy score, the planner against all 4', {
                               'joint': True, 'train.joint_samples': 4,
                               'train.prediction_score': 'energy',
                               'train.joint_sample_steps': 4}),
    'joint_l1_m4': ('joint stage with 4 single-step samples, each regressed onto the log '
                    '(the paper\'s loss), the planner against all 4', {
                        'joint': True, 'train.joint_samples': 4}),
    'joint_diverse': ('joint stage without L_pred and without planner gradients into the '
                      'predictor', {'joint': True, 'train.loss_weights.prediction': 0.0,
                                    'train.planner_grad_to_ev': False}),
}


def pin_defined(pinned: dict, until: dict) -> dict:
  """`pinned` (lever -> config values) with `until` (a config as it was) under every lever
  defined so far: each keeps that config, its older pins winning, so its stored runs stay its own
  when the config file moves on."""
  return {lever: {**until, **pinned.get(lever, {})} for lever in LEVERS}


# configs/synthetic.py as it was until 2026-12-24 (8000 + 2000 steps, the one cosine through the
# joint stage, the planner's gradient into the predictor in full): every lever above ran on it,
# and keeps it (applied before the lever's own values, at size 'full'), so its runs stay its own
SYNTHETIC_UNTIL_1224 = {'train.pretrain_steps': 8000, 'train.num_steps': 10000,
                        'train.joint_learning_rate': 0.0, 'train.joint_warmup_steps': 0,
                        'train.planner_grad_scale': 1.0}
PINNED = pin_defined({}, SYNTHETIC_UNTIL_1224)
# configs/default.py's joint stage (1000 + 300 steps; at 2e-3 peak the one cosine is at
# 3.6e-4 -> 1e-4 through it) against configs/synthetic.py's since 2026-12-24: --size default,
# from `joint`'s pre-training at step 1000
DEFAULT_PRE = {'joint': True, 'pretrain_of': 'joint'}
LEVERS.update({
    'joint_pg0.1': ('configs/default.py\'s joint stage with a tenth of the planner\'s gradient '
                    'into the predictor (train.planner_grad_scale 0.1; --size default)',
                    {**DEFAULT_PRE, 'train.planner_grad_scale': 0.1}),
    'joint_jlr6e-4_pg0.1': ('the joint stage on its own warm-up (30 steps) + cosine at 6e-4, a '
                            'tenth of the planner\'s gradient into the predictor (--size default)',
                            {**DEFAULT_PRE, 'train.joint_learning_rate': 6e-4,
                             'train.joint_warmup_steps': 30, 'train.planner_grad_scale': 0.1}),
    'joint_jlr1e-3_pg0.1': ('the joint stage on its own warm-up (30 steps) + cosine at 1e-3, a '
                            'tenth of the planner\'s gradient into the predictor (--size default)',
                            {**DEFAULT_PRE, 'train.joint_learning_rate': 1e-3,
                             'train.joint_warmup_steps': 30, 'train.planner_grad_scale': 0.1}),
    'joint_jlr2e-3_pg0.1': ('the joint stage on its own warm-up (30 steps) + cosine at 2e-3 (the '
                            'pre-training\'s peak), a tenth of the planner\'s gradient into the '
                            'predictor (--size default)',
                            {**DEFAULT_PRE, 'train.joint_learning_rate': 2e-3,
                             'train.joint_warmup_steps': 30, 'train.planner_grad_scale': 0.1}),
})
# configs/default.py as it was until 2026-12-24 (the paper's joint stage: the one cosine, the
# planner's gradient into the predictor in full): every lever above ran on it and keeps it at
# size 'default'; since then configs/default.py is joint_jlr1e-3_pg0.1's config
DEFAULT_UNTIL_1224 = {'train.joint_learning_rate': 0.0, 'train.joint_warmup_steps': 0,
                      'train.planner_grad_scale': 1.0}
PINNED_DEFAULT = pin_defined({}, DEFAULT_UNTIL_1224)
# configs/synthetic.py as it is (11000 + 2000, the joint stage of 2026-12-24): the peak learning
# rate x2 was 0.13 m ahead after a 3000-step pre-training and gave it back in the old joint stage
LEVERS.update({
    'joint_lr2e-3': ('peak learning rate 2e-3 instead of 1e-3 in the pre-training, then the '
                     'config\'s joint stage (its own schedule at 3e-4)',
                     {'joint': True, 'train.learning_rate': 2e-3}),
    # the joint stage's own peak above 3e-4, from joint_pre11k's pre-training (configs/default.py's
    # joint stage gained from 3.6e-4 -> 1e-3)
    'joint_pre11k_jlr6e-4_pg0.1': ('joint_pre11k_jlr3e-4_pg0.1 (the config) with the joint '
                                   'stage\'s peak at 6e-4',
                                   {**PRE11K, 'train.joint_learning_rate': 6e-4}),
    'joint_pre11k_jlr1e-3_pg0.1': ('joint_pre11k_jlr3e-4_pg0.1 (the config) with the joint '
                                   'stage\'s peak at 1e-3',
                                   {**PRE11K, 'train.joint_learning_rate': 1e-3}),
    # the planner's parts at 1e-3 (the best plan L2 above), the predictor at 3e-4 (its best)
    'joint_pre11k_jlr1e-3_pred0.3': ('joint_pre11k_jlr1e-3_pg0.1 with the predictor\'s joint '
                                     'rate at 0.3x (train.joint_predictor_lr_scale): the control '
                                     'MLP and the cost weights at 1e-3, the predictor at 3e-4',
                                     {**PRE11K, 'train.joint_learning_rate': 1e-3,
                                      'train.joint_predictor_lr_scale': 0.3}),
})
# the diffusion steps the denoiser trains at: of the K = 100 only ddim_steps (3 in
# configs/default.py, 5 in configs/synthetic.py) are ever queried by the samples, and the joint
# stage's single step is the first of them (2026-12-24, later)
LEVERS.update({
    'joint_sss1': ('every training sample\'s diffusion step drawn from the DDIM sampler\'s '
                   '(predictor.sampler_step_share 1), then the config\'s joint stage',
                   {'joint': True, 'predictor.sampler_step_share': 1.0}),
    'joint_sss0.5': ('half the training samples\' diffusion steps drawn from the DDIM sampler\'s, '
                     'the rest uniform (predictor.sampler_step_share 0.5), then the config\'s '
                     'joint stage', {'joint': True, 'predictor.sampler_step_share': 0.5}),
})
# configs/synthetic.py as it was from 2026-12-24 until 4 noise draws (11000 + 2000 steps, one
# draw): every lever above ran on it, and keeps it at size 'full' (under the older pins, which
# name their own steps); the noise-draw levers below run on the config as it is
SYNTHETIC_UNTIL_NOISE4 = {'predictor.noise_draws': 1, 'train.pretrain_steps': 11000,
                          'train.num_steps': 13000}
PINNED = pin_defined(PINNED, SYNTHETIC_UNTIL_NOISE4)
LEVERS.update({
    # more (window, noise) pairs per update at the config's training time: 4 draws of (k, noise)
    # per encoded window make a pre-training step 1.52x and a joint step 1.23x as long (the
    # encoder runs once; scratch timing of the batch-16 steps, 2026-12-24), so 6800 pre-training
    # steps instead of 11000 fill the same minutes
    'joint_noise4_eq': ('4 noise draws per encoded window in the DDPM loss '
                        '(predictor.noise_draws 4) in the config\'s training time: 6800 + 2000 '
                        'steps', {'joint': True, 'predictor.noise_draws': 4,
                                  'train.pretrain_steps': 6800, 'train.num_steps': 8800}),
    # 8 draws: a step about 2.2x / 1.54x as long (extrapolated from 1, 2 and 4 draws: about 15 /
    # 9 ms per extra draw), so 4300 pre-training steps
    'joint_noise8_eq': ('8 noise draws per encoded window in the DDPM loss '
                        '(predictor.noise_draws 8) in about the config\'s training time: 4300 + '
                        '2000 steps', {'joint': True, 'predictor.noise_draws': 8,
                                       'train.pretrain_steps': 4300, 'train.num_steps': 6300}),
})
# levers added from here on (LEVERS.update) ran on configs/synthetic.py as it was then:
# joint_noise4_eq's config (until 2026-12-24, night: SYNTHETIC_UNTIL_PRE13600 below keeps it)
# configs/default.py as it was until 2 noise draws (2026-12-24, evening; one draw, the paper's):
# every lever above ran on it and keeps it at size 'default' (under the older pins); the
# noise-draw levers below name their own
DEFAULT_UNTIL_NOISE2 = {'predictor.noise_draws': 1}
PINNED_DEFAULT = pin_defined(PINNED_DEFAULT, DEFAULT_UNTIL_NOISE2)
# noise draws on configs/default.py (--size default; 2026-12-24, evening): its training is a small
# part of the main job's minutes (1300 steps of 56-74 ms; the rest is data, compiling and
# validation), and 4 draws make a step 1.29x (pre-training) / 1.23x (joint) as long (scratch
# timing, alone, batch 16), about 20 s in all: the config's steps, not fewer. Levers added after
# this block run on configs/default.py as it is at size default: joint_noise2_same_steps's config
LEVERS.update({
    'joint_noise4_same_steps': ('4 noise draws per encoded window in the DDPM loss '
                                '(predictor.noise_draws 4) at the config\'s steps (about 20 s '
                                'more of training on configs/default.py; --size default)',
                                {'joint': True, 'predictor.noise_draws': 4}),
    'joint_noise2_same_steps': ('2 noise draws per encoded window in the DDPM loss '
                                '(predictor.noise_draws 2) at the config\'s steps (--size '
                                'default)', {'joint': True, 'predictor.noise_draws': 2}),
    # 4 draws gain after pre-training and its joint stage gave it back on seeds 0 and 1: the
    # predictor's joint rate at 0.3x (the control MLP and the cost weights keep 1e-3), from the
    # same pre-training
    'joint_noise4_pred0.3': ('joint_noise4_same_steps with the predictor\'s joint rate at 0.3x '
                             '(train.joint_predictor_lr_scale; the control MLP and the cost '
                             'weights at 1e-3), from its pre-training (--size default)',
                             {'joint': True, 'pretrain_of': 'joint_noise4_same_steps',
                              'predictor.noise_draws': 4,
                              'train.joint_predictor_lr_scale': 0.3}),
    # the same slower joint predictor on the 2-draw pre-training (the config since 2026-12-24,
    # evening)
    'joint_noise2_pred0.3': ('joint_noise2_same_steps (the config) with the predictor\'s joint '
                             'rate at 0.3x (train.joint_predictor_lr_scale; the control MLP and '
                             'the cost weights at 1e-3), from its pre-training (--size default)',
                             {'joint': True, 'pretrain_of': 'joint_noise2_same_steps',
                              'predictor.noise_draws': 2,
                              'train.joint_predictor_lr_scale': 0.3}),
})
# configs/synthetic.py as it was from 4 noise draws until 2026-12-24 (night): joint_noise4_eq's
# 6800 + 2000 steps. Every lever above keeps them at size 'full' (under the older pins, which
# name their own steps); the config as it is now is joint_noise4_pre13600's.
SYNTHETIC_UNTIL_PRE13600 = {'train.pretrain_steps': 6800, 'train.num_steps': 8800}
PINNED = pin_defined(PINNED, SYNTHETIC_UNTIL_PRE13600)
# configs/synthetic.py's steps were sized on a machine about 2x slower than the one of
# 2026-12-24 (night): there joint_noise4_eq (the config until then) trained in 13.9 min alone,
# half its 30-min budget. Twice the pre-training (about 10 min more there) at the config's joint
# stage; levers added from here on run on configs/synthetic.py as it is: this one's config
STEPS13600 = {'joint': True, 'predictor.noise_draws': 4, 'train.pretrain_steps': 13600,
              'train.num_steps': 15600}
LEVERS.update({
    'joint_noise4_pre13600': ('the config (4 noise draws) with twice its pre-training: 13600 + '
                              '2000 steps', STEPS13600),
})
# its joint stage took back part of what the longer pre-training gained on seed 0 (minADE 1.10 ->
# 1.12 m, against 1.22 -> 1.17 at 6800): the predictor's joint rate lower, from the same
# pre-training (the control MLP and the cost weights keep 3e-4)
PRE13600 = {**STEPS13600, 'pretrain_of': 'joint_noise4_pre13600'}
LEVERS.update({
    'joint_noise4_pre13600_pred0.3': ('joint_noise4_pre13600 with the predictor\'s joint rate at '
                                      '0.3x (train.joint_predictor_lr_scale), from its '
                                      'pre-training',
                                      {**PRE13600, 'train.joint_predictor_lr_scale': 0.3}),
    'joint_noise4_pre13600_pred0': ('joint_noise4_pre13600 with the predictor held fixed in the '
                                    'joint stage (train.joint_predictor_lr_scale 0: the control '
                                    'MLP and the cost weights learn through its samples), from '
                                    'its pre-training',
                                    {**PRE13600, 'train.joint_predictor_lr_scale': 0.0}),
})
# the pre-training's peak learning rate, in the config's steps and minutes (the joint stage keeps
# its own, train.joint_learning_rate 3e-4): 2e-3 first (on 11000 + 2000 steps of one draw it
# gave minADE -0.03 m on seed 0, joint_lr2e-3, and was not run on more seeds); on seed 0 that
# pre-trained to 1.16 m against the config's 1.10, its denoising loss higher in every 1000
# steps, so then the other way, 5e-4 (the paper's, at batch 512)
LEVERS.update({
    f'joint_noise4_pre13600_lr{lr}': (f'joint_noise4_pre13600 (the config) with the '
                                      f'pre-training\'s peak learning rate at {lr} '
                                      '(train.learning_rate; 1e-3 in the config), in the same '
                                      'steps and minutes',
                                      {**STEPS13600, 'train.learning_rate': float(lr)})
    for lr in ('2e-3', '5e-4')
})
# the weights' moving average on the config's steps: on seed 0 at 8000 + 2000 steps it gave minADE
# -0.05 / -0.02 m after pre-training / at the end on 500 scenes (joint_ema), -0.03 / -0.01 m on
# 2000 (joint_data4x_ema), and it was not measured on more seeds; it costs no training time (one
# tree update per step)
LEVERS.update({
    'joint_noise4_pre13600_ema': ('joint_noise4_pre13600 (the config) validated and evaluated '
                                  'with a moving average of the weights (train.ema_decay 0.999: '
                                  'about the last 1000 steps), in the same steps and minutes',
                                  {**STEPS13600, 'train.ema_decay': 0.999}),
})
# configs/synthetic.py as it was until 2026-12-25: joint_noise4_pre13600's, without the moving
# average. Every lever above keeps it at size 'full'; the config as it is now is
# joint_noise4_pre13600_ema's, and levers added from here on run on it
SYNTHETIC_UNTIL_EMA = {'train.ema_decay': 0.0}
PINNED = pin_defined(PINNED, SYNTHETIC_UNTIL_EMA)
# the config's 13600 + 2000 steps trained in 21-23 min alone at this machine's usual rate, and
# more updates is the lever that has moved minADE most (6800 -> 13600 pre-training steps: -0.11 m
# on 3 seeds); its held-out windows score no worse than its first training windows (seed 0:
# minADE 1.11 vs 1.23 m), so it is not memorising them. 3400 more pre-training steps (about 4.5
# min at the usual rate, 27 min in all) at the config's joint stage
STEPS17000 = {'joint': True, 'train.pretrain_steps': 17000, 'train.num_steps': 19000}
LEVERS.update({
    'joint_noise4_pre17000_ema': ('the config (joint_noise4_pre13600_ema) with 3400 more '
                                  'pre-training steps: 17000 + 2000', STEPS17000),
})
# on seed 0 its joint stage gave back 0.04 m of minADE (1.057 -> 1.099 m; the config's: 1.076 ->
# 1.109): the predictor's joint rate lower (0.3x: its peak 9e-5, about the pre-training's rate
# where it ends, so the joint stage does not heat the predictor up again), from the same
# pre-training; the control MLP and the cost weights keep 3e-4
PRE17000 = {**STEPS17000, 'pretrain_of': 'joint_noise4_pre17000_ema'}
LEVERS.update({
    'joint_noise4_pre17000_ema_pred0.3': ('joint_noise4_pre17000_ema with the predictor\'s joint '
                                          'rate at 0.3x (train.joint_predictor_lr_scale), from '
                                          'its pre-training',
                                          {**PRE17000, 'train.joint_predictor_lr_scale': 0.3}),
})
# the same on the config's own pre-training (13600 steps): is the gain the lower joint rate's,
# in the config's minutes? (Without the moving average, joint_noise4_pre13600_pred0.3 ended
# level with its config, 1.06 m on 3 seeds)
LEVERS.update({
    'joint_noise4_pre13600_ema_pred0.3': ('the config (joint_noise4_pre13600_ema) with the '
                                          'predictor\'s joint rate at 0.3x '
                                          '(train.joint_predictor_lr_scale), from its '
                                          'pre-training',
                                          {**STEPS13600, 'pretrain_of': 'joint_noise4_pre13600_ema',
                                           'train.joint_predictor_lr_scale': 0.3}),
})
# The config's runs sampled otherwise, no training (`evaluate_of`): its M = 10 samples the k-means
# centres of k x 10 DDIM draws (predictor.oversample k = 5 or 3; jaxplan.clustering), each its
# cluster's mean, 10 Lloyd iterations from the first 10 draws
SAMPLED13600 = {**STEPS13600, 'evaluate_of': 'joint_noise4_pre13600_ema'}
LEVERS.update({
    'joint_noise4_pre13600_ema_k5': ('the config (joint_noise4_pre13600_ema), its M samples the '
                                     'k-means centres of 5 M draws (predictor.oversample 5), '
                                     'no training',
                                     {**SAMPLED13600, 'predictor.oversample': 5}),
    'joint_noise4_pre13600_ema_k3': ('the config (joint_noise4_pre13600_ema), its M samples the '
                                     'k-means centres of 3 M draws (predictor.oversample 3), '
                                     'no training',
                                     {**SAMPLED13600, 'predictor.oversample': 3}),
})
# configs/synthetic.py as it was until 2026-12-25 (later): M plain DDIM draws. Every lever above
# keeps it at size 'full'; the config as it is now is joint_noise4_pre13600_ema_k3's (the same
# training as joint_noise4_pre13600_ema, its samples the k-means centres of 3 M draws)
SYNTHETIC_UNTIL_K3 = {'predictor.oversample': 1}
PINNED = pin_defined(PINNED, SYNTHETIC_UNTIL_K3)
# DDIM's stochasticity (predictor.eta) on the k-means sampler: in bench/sampler_sweep.py's key,
# eta 0.5 gave minADE -0.018 m, better in every seed (bench/results/sampler_sweep.md)
LEVERS.update({
    'joint_noise4_pre13600_ema_k3_eta0.5': ('joint_noise4_pre13600_ema_k3 with DDIM eta 0.5 '
                                            '(predictor.eta), no training',
                                            {**SAMPLED13600, 'predictor.eta': 0.5}),
})
# Where the config's precision is lost (bench/results/predictor_errors.md, 3 seeds): the samples'
# error is along the path (2.57 m against 0.93 m across it at the 5 s endpoint, (r)), and slow
# agents (0.5-5 m/s: starting, stopping, yielding) are precise at 0.39 (r) against 0.95 for
# standing ones. Where a vehicle yields is where two lanes cross or merge:
# the CONFLICT edges (joint_conflict, on the 2026-12-22 config, seed 0: minADE level after
# pre-training, energy score better by 0.06-0.13 m) on the config as it is, in the same steps
LEVERS.update({
    'joint_noise4_pre13600_ema_k3_conflict': ('the config (joint_noise4_pre13600_ema_k3) with '
                                              'CONFLICT edges in the lane graph '
                                              '(data.conflict_distance 3 m, '
                                              'predictor.lane_edge_types 6), in the same steps',
                                              {**STEPS13600, 'data.conflict_distance': 3.0,
                                               'predictor.lane_edge_types': 6}),
})
# The truth simulates every agent of the scene; the model sees the EV's 10 nearest, and a scene
# holds 5.1 more on average. Taking those out of the true draws moves the observed agents'
# conditional mean by 0.31 m per agent (bench/results/observability.md, 2026-12-22), which
# was judged "not the lever" against a fit then at 1.6 m per agent. The config's one-shot
# conditional mean is now at 1.21 m against the truth's 0.36-0.79 m (denoiser_fit.md), so it
# may be half of what is left. A scratch count on the held-out windows agrees: 11 % of the 892
# scored vehicles follow a leader (the nearest vehicle 0-40 m ahead within 2.5 m of their
# heading line) the model does not see, and 37 % come within 8 m of an unseen vehicle in the
# next 5 s. Observing 16 (data.num_agents), scored on the same 10 nearest (eval.scored_agents,
# so that every number compares with the other levers'), in the same steps
LEVERS.update({
    'joint_noise4_pre13600_ema_k3_agents16': ('the config (joint_noise4_pre13600_ema_k3) '
                                              'observing the EV\'s 16 nearest agents '
                                              '(data.num_agents), scored on the 10 nearest as '
                                              'every other lever (eval.scored_agents), in the '
                                              'same steps',
                                              {**STEPS13600, 'data.num_agents': 16,
                                               'eval.scored_agents': 10}),
})
# configs/synthetic.py as it was until 2026-12-25 (night): the EV's 10 nearest agents observed
# and scored. Every lever above keeps it at size 'full' (joint_noise4_pre13600_ema_k3_agents16's
# own values win); the config as it is now is that lever's
SYNTHETIC_UNTIL_AGENTS16 = {'data.num_agents': 10, 'eval.scored_agents': 0}
PINNED = pin_defined(PINNED, SYNTHETIC_UNTIL_AGENTS16)
# The config's minutes at 16 agents: a pre-training step 1.09-1.29x (median about 1.15) and a
# joint step about 1.27x as long as at 10 (timed interleaved, idle: about 100 / 115 ms at 10,
# 115 / 146 ms at 16), so 11400 + 2000 steps at 16 cost what 13600 + 2000 cost at 10 (about
# 1600 s of steps either way)
LEVERS.update({
    'agents16_pre11400': ('the config (16 agents observed, 10 scored) in the minutes of the 10-agent '
                          'config: 11400 + 2000 steps', {'joint': True,
                                                         'train.pretrain_steps': 11400,
                                                         'train.num_steps': 13400}),
})
# against the draws that keep the hidden junction choices (true_*), then against those that draw
# them again (true_redrawn_*: closer to the future given the observable past; jaxplan.data.redraws)
# and against those that also draw the drivers' hidden parameters again (true_drivers_*: (d), wider
# than the future given the past: the two bracket it)
COLUMNS = ('minADE m', 'minFDE m', 'coverage', 'precision', 'diversity ratio',
           'energy score m', 'sample diversity m', 'coverage (r)', 'precision (r)', 'ratio (r)',
           'energy score (r) m', 'coverage (d)', 'precision (d)', 'ratio (d)',
           'energy score (d) m', 'plan L2 at 5 s m', 'collision')
_LATER = ('coverage', 'precision', 'diversity_ratio', 'energy_score')
REDRAWN = tuple('true_redrawn_' + k for k in _LATER)
DRIVERS = tuple('true_drivers_' + k for k in _LATER)
KEYS = ('min_ade', 'min_fde', 'true_coverage', 'true_precision', 'true_diversity_ratio',
        'true_energy_score', 'diversity') + REDRAWN + DRIVERS + (
            'plan_l2_5s', 'collision')  # the planner on the samples (ours, validation)


# the config file each --size stands for
CONFIG_NAME = {'default': 'configs/default.py', 'full': 'configs/synthetic.py',
               'smoke': 'configs/synthetic.py:smoke'}


def base_config(size: str):
  if size == 'default':
    return default_config.get_config()
  return synthetic_config.get_config(size)


def lever_config(size: str, lever: str, seed: int):
  c = base_config(size)
  c.seed = seed
  c.input.shuffle_seed = seed
  joint = False
  pins = {'full': PINNED, 'default': PINNED_DEFAULT}.get(size, {}).get(lever, {})
  for key, value in list(pins.items()) + list(LEVERS[lever][1].items()):
    if key == 'joint':
      joint = value
      continue
    if key in ('pretrain_of', 'evaluate_of'):
      continue
    node, leaf = c, key.split('.')
    for k in leaf[:-1]:
      node = node[k]
    node[leaf[-1]] = value(node[leaf[-1]]) if callable(value) else value
  if not joint:
    c.train.num_steps = c.train.pretrain_steps
  # joint levers validate at the end of pre-training too: that row is the shared pre-training's
  c.train.eval_every = c.train.pretrain_steps if joint else c.train.num_steps
  # joint levers keep the end of their pre-training too: levers that differ only in their joint
  # stage start from it (`pretrain_of`)
  c.train.checkpoint_every = c.train.pretrain_steps if joint else c.train.num_steps
  return c


def validation_at(workdir: str, step: int) -> dict:
  """The validation metrics logged at `step` (metrics.csv), or {} if none were."""
  out = {}
  with open(os.path.join(workdir, 'metrics.csv')) as f:
    for row in csv.DictReader(f):
      if row['split'] == 'val' and int(row['step']) == step:
        out[row['name']] = float(row['value'])
  return out


# keys added after runs of this bench were saved: left out of the hash at the value those runs
# trained with (jaxplan.train.loop.LEGACY_DEFAULTS), so the saved runs stay found
ADDED_KEYS = tuple(f'predictor.{k}' for k in (
    'loss_weighting', 'snr_gamma', 'denoiser', 'skip_connection', 'sample_space', 'state_scale',
    'state_scale_power', 'residual_frame', 'noise_draws', 'input_scale', 'mean_head',
    'mean_head_weight', 'cond_dropout', 'guidance', 'sampler_step_share', 'oversample',
    'reduce', 'reduce_iters')) + (
        'train.joint_batch_size', 'train.joint_learning_rate', 'train.joint_warmup_steps',
        'train.planner_grad_scale', 'train.joint_predictor_lr_scale', 'eval.scored_agents')


def run_hash(cfg) -> str:
  """config_hash without eval.true_draw_routes and planner.test.track_best: which true draws
  validation scores against and which iterate the test-setting planner returns change neither
  the training nor this bench's prediction metrics; a run made before the redrawn kind existed
  gets its true_redrawn_* metrics from its final checkpoint (`draw_metrics`). Keys of
  ADDED_KEYS at their old value are left out too. The synthetic generator's code
  (synthetic.source_digest) is in: a run on other scenes is never reused."""
  c = cfg.copy_and_resolve_references()
  with c.unlocked():
    c.generator_source = source_digest()
    if 'true_draw_routes' in c.eval:
      del c.eval['true_draw_routes']
    if 'track_best' in c.planner.test:
      del c.planner.test['track_best']
    # where a run keeps checkpoints changes nothing it trains (a resume is exact): hashed at the
    # value the saved runs had, so they stay found
    c.train.checkpoint_every = c.train.num_steps
    for key in ADDED_KEYS:
      node, leaf = key.rsplit('.', 1)
      if leaf in c[node] and c[node][leaf] == LEGACY_DEFAULTS[key]:
        del c[node][leaf]
  return config_hash(c)


def run_lever(size: str, lever: str, seed: int, workroot: str):
  """(final validation metrics, training minutes) of one lever and seed; reused when done."""
  cfg = lever_config(size, lever, seed)
  wd = os.path.join(workroot, size, f'{lever}-s{seed}-{run_hash(cfg)}')
  done = os.path.join(wd, 'lever.json')
  if os.path.exists(done):
    with open(done) as f:
      out = json.load(f)
    if _add_draw_metrics(out['metrics'], cfg, wd):
      with open(done, 'w') as f:
        json.dump(out, f, indent=1)
    return out
  if 'evaluate_of' in LEVERS[lever][1]:
    return evaluate_lever(size, lever, seed, workroot, cfg, wd)
  source = LEVERS[lever][1].get('pretrain_of')
  if source and not checkpoint_step(wd):
    start_from_pretraining(size, source, seed, workroot, cfg, wd)
  start = checkpoint_step(wd)            # an interrupted run resumes from its last checkpoint
  t0 = time.time()
  final, _ = train_and_evaluate(cfg, wd, progress=True)
  out = {'metrics': final, 'minutes': (time.time() - t0) / 60 + logged_minutes(wd, start),
         'steps': (cfg.train.pretrain_steps, cfg.train.num_steps)}
  if start:
    out['resumed_at'] = start
  if source:
    out['pretrain_of'] = source
  _add_draw_metrics(out['metrics'], cfg, wd)
  if cfg.train.num_steps > cfg.train.pretrain_steps:
    out['pretrain_metrics'] = validation_at(wd, cfg.train.pretrain_steps)
  with open(done, 'w') as f:
    json.dump(out, f, indent=1)
  return out


# keys that act in the joint stage only (jaxplan.train.step.joint_loss, the joint schedule) and
# in evaluation: two runs that differ only in these have the same pre-training
JOINT_ONLY_KEYS = ('train.loss_weights', 'train.joint_samples', 'train.prediction_score',
                   'train.joint_sample_steps', 'train.cost_scale', 'train.include_ev',
                   'train.include_agents', 'train.planner_grad_to_agents',
                   'train.planner_grad_to_ev', 'train.learn_weights', 'train.joint_batch_size',
                   'train.joint_learning_rate', 'train.joint_warmup_steps',
                   'train.planner_grad_scale', 'train.joint_predictor_lr_scale', 'eval.scored_agents')


def _same_outside(cfg, source_cfg, keys, sections=()) -> bool:
  """Whether the two configs hash alike (run_hash) once `keys` (dotted) and whole `sections` of
  `cfg` are set to the source's; a key the source lacks is removed."""
  c = cfg.copy_and_resolve_references()
  with c.unlocked():
    for key in keys:
      node, leaf = key.rsplit('.', 1)
      if leaf in source_cfg[node]:
        c[node][leaf] = source_cfg[node][leaf]
      elif leaf in c[node]:
        del c[node][leaf]
    for section in sections:
      c[section] = source_cfg[section]
  return run_hash(c) == run_hash(source_cfg)


def same_pretraining(cfg, source_cfg) -> bool:
  """Whether `cfg` pre-trains exactly as `source_cfg` does: equal once the joint-only keys
  (JOINT_ONLY_KEYS) are set to the source's values."""
  return _same_outside(cfg, source_cfg, JOINT_ONLY_KEYS)


def same_training(cfg, source_cfg) -> bool:
  """Whether `cfg` trains exactly as `source_cfg` does (`evaluate_of`): equal once the keys that
  only change how a trained model is sampled (loop.SAMPLING_KEYS) and the eval section are set
  to the source's."""
  return _same_outside(cfg, source_cfg, SAMPLING_KEYS, ('eval',))


def evaluate_lever(size: str, lever: str, seed: int, workroot: str, cfg, wd: str) -> dict:
  """A lever that trains as lever `evaluate_of` does and is sampled or evaluated otherwise: that
  run's checkpoints at the end of its pre-training and at its end validated with `cfg`, as
  training validates (`loop.make_validation`); no training (its minutes are the source's)."""
  from jaxplan.train.checkpoint import load_trained
  source = LEVERS[lever][1]['evaluate_of']
  src_cfg = lever_config(size, source, seed)
  if not same_training(cfg, src_cfg):
    raise ValueError(f'{wd}: evaluate_of {source!r}, but the two configs differ outside how '
                     'the model is sampled and evaluated (loop.SAMPLING_KEYS, eval): they do '
                     'not train the same')
  trained = run_lever(size, source, seed, workroot)
  src_wd = os.path.join(workroot, size, f'{source}-s{seed}-{run_hash(src_cfg)}')
  val_src = pipeline.make_source(cfg, 'val', progress=False)
  pre, end = cfg.train.pretrain_steps, cfg.train.num_steps
  out = {'minutes': trained['minutes'], 'steps': trained['steps'], 'evaluate_of': source}
  validation = None
  for name, step in (('metrics', end), ('pretrain_metrics', pre)):
    if name == 'pretrain_metrics' and pre >= end:
      continue
    model, params, _ = load_trained(cfg, src_wd, val_src, step=step)
    validation = validation or make_validation(cfg, model, val_src)   # built once
    out[name] = {'step': step, **validation(params)}
  os.makedirs(wd, exist_ok=True)
  with open(os.path.join(wd, 'lever.json'), 'w') as f:
    json.dump(out, f, indent=1)
  return out


def start_from_pretraining(size: str, source: str, seed: int, workroot: str, cfg, wd: str):
  """Starts run folder `wd` (lever config `cfg`) from lever `source`'s checkpoint at the end of
  its pre-training, running `source` first if it has not run: its checkpoint and the metrics it
  logged up to there are copied, so `wd` resumes there (bit for bit what its own pre-training
  would have given) and its training minutes include the shared pre-training's."""
  src_cfg = lever_config(size, source, seed)
  if not same_pretraining(cfg, src_cfg):
    raise ValueError(f'{wd}: pretrain_of {source!r}, but the two configs differ outside the '
                     f'joint stage (JOINT_ONLY_KEYS): they do not share a pre-training')
  pre = cfg.train.pretrain_steps
  src = os.path.join(workroot, size, f'{source}-s{seed}-{run_hash(src_cfg)}')
  if not os.path.isdir(os.path.join(src, 'checkpoints', str(pre))):
    run_lever(size, source, seed, workroot)
  step_dir = os.path.join(src, 'checkpoints', str(pre))
  if not os.path.isdir(step_dir):
    raise FileNotFoundError(f'{step_dir}: {source!r} kept no checkpoint at the end of its '
                            f'pre-training (step {pre}); delete {src} to run it again')
  os.makedirs(os.path.join(wd, 'checkpoints'), exist_ok=True)
  shutil.copytree(step_dir, os.path.join(wd, 'checkpoints', str(pre)))
  with open(os.path.join(src, 'metrics.csv')) as f_in:
    rows = list(csv.DictReader(f_in))
  with open(os.path.join(wd, 'metrics.csv'), 'w', newline='') as f_out:
    w = csv.DictWriter(f_out, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(r for r in rows if int(r['step']) <= pre)


def _add_draw_metrics(metrics: dict, cfg, workdir: str) -> bool:
  """Adds to `metrics` (in place) the redrawn / drivers metrics it lacks (kinds of draw the
  run's validation did not score); True if it added any."""
  missing = [routes for routes, keys in (('redrawn', REDRAWN), ('drivers', DRIVERS))
             if keys[0] not in metrics]
  for routes in missing:
    metrics.update(draw_metrics(cfg, workdir, routes))
  return bool(missing)


def draw_metrics(cfg, workdir: str, routes: str) -> dict:
  """true_<routes>_* of a finished run's final checkpoint (kinds of draw its validation did
  not score), with validation's key: the samples its true_* metrics scored."""
  from jaxplan.eval.run import true_distribution
  from jaxplan.train.checkpoint import load_trained
  src = pipeline.make_source(cfg, 'val')
  model, params, _ = load_trained(cfg, workdir, src)
  ci = true_distribution(cfg, model, params, src, jax.random.key(cfg.seed + 1), routes=routes)
  return {PREFIX[routes] + k: v[0] for k, v in ci.items()}


DRAW_LABEL = {'kept': 'kept routes', 'redrawn': 'routes redrawn',
              'drivers': 'routes and drivers redrawn'}


def reference_config(cfg):
  """The config the references are computed on: `cfg`, or where it scores only the nearest
  eval.scored_agents agents, its data of just those (CTRV and the true draws are per agent,
  the same whatever else the data holds)."""
  n = cfg.eval.get('scored_agents', 0)
  if n > 0:
    cfg = cfg.copy_and_resolve_references()
    cfg.data.num_agents, cfg.eval.scored_agents = n, 0
  return cfg


def references(size: str):
  """name -> {metric: value} for CTRV and the true-draw floors on the size's held-out split."""
  cfg = reference_config(base_config(size))
  e = cfg.eval
  src = pipeline.make_source(cfg, 'val')
  reds = {routes: redraws_lib.val_redraws(cfg, src, routes) for routes in redraws_lib.ROUTES}
  red = reds['kept']
  horizon = red.future.shape[3]
  m = e.num_samples

  @jax.jit
  def ctrv_errors(batch):
    pred = baselines.ctrv(batch, horizon)[:, None, 1:, :, :2]
    sa_valid = batch.future_valid[:, 1:] & batch.agents_valid[:, 1:, -1:]
    return M.min_ade_fde(pred, batch.future[:, 1:, :, :2], sa_valid)

  errs = []
  for arrays, valid in pipeline.eval_batches(src, e.batch_size, -1):
    ade, fde, ok = jax.device_get(ctrv_errors(pipeline.to_batch(arrays)))
    ok = ok & valid
    errs.append((ade[ok], fde[ok]))
  ctrv = {'min_ade': float(np.mean(np.concatenate([a for a, _ in errs]))),
          'min_fde': float(np.mean(np.concatenate([f for _, f in errs])))}

  @jax.jit
  def ctrv_dist(batch, draws, valid, key):
    return _scored(baselines.ctrv(batch, horizon)[:, None], draws, valid, batch)

  @jax.jit
  def halves(batch, draws, valid, key):      # the truth as a sampler: half the draws vs the rest
    h = draws.shape[1] // 2
    return _scored(draws[:, :h], draws[:, h:], valid[:, h:], batch)

  j = red.future.shape[1]
  sampler = f'{j // 2} true re-draws as samples vs the other {j - j // 2}'
  rows = {'CTRV (M = 1)': ctrv}
  rows.update({f'{sampler} ({DRAW_LABEL[routes]})': {} for routes in redraws_lib.ROUTES})
  for routes in redraws_lib.ROUTES:
    prefix = PREFIX[routes]
    ci = _rows({'ctrv': ctrv_dist, 'halves': halves}, src, reds[routes], e.batch_size)
    ctrv.update({f'{prefix}{k}': v[0] for k, v in ci['ctrv'].items()})
    ctrv[f'{prefix}diversity_ratio'] = float('nan')
    rows[f'{sampler} ({DRAW_LABEL[routes]})'].update(
        {f'{prefix}{k}': v[0] for k, v in ci['halves'].items()})

  arrays = pipeline.stack([src[int(i)] for i in red.index])
  fut, fv = arrays['future'], arrays['future_valid'] & arrays['agents_valid'][:, :, -1:]
  for routes, label in DRAW_LABEL.items():
    draws = reds[routes].future
    for name, k in (('one true re-draw (M = 1)', 1),
                    (f'best of {min(m, draws.shape[1])} true re-draws', m)):
      ade, fde, ok = jax.device_get(M.min_ade_fde(
          jnp.asarray(draws[:, :k, 1:, :, :2]), jnp.asarray(fut[:, 1:, :, :2]),
          jnp.asarray(fv[:, 1:])))
      rows[f'{name}, {label}'] = {'min_ade': float(ade[ok].mean()),
                                  'min_fde': float(fde[ok].mean())}
  typical = {routes: log_typicality(src, reds[routes]) for routes in redraws_lib.ROUTES}
  return rows, len(src), len(red.index), typical


def log_typicality(src, red) -> dict:
  """Is the log a typical member of the true draws? Per agent (valid at the last step in the
  log and in every draw), the endpoint distance to the nearest of draws 0..J-2, for the log and
  for draw J-1 (itself a draw). Equal distributions: the draws describe the log's distribution;
  the log far closer: the draws share something with the log that the past does not show."""
  arrays = pipeline.stack([src[int(i)] for i in red.index])
  log = arrays['future'][:, 1:, -1, :2]
  ok = arrays['future_valid'][:, 1:, -1] & arrays['agents_valid'][:, 1:, -1]
  draws = red.future[:, :, 1:, -1, :2]
  ok = ok & red.future_valid[:, :, 1:, -1].all(1)
  d_log = np.linalg.norm(draws[:, :-1] - log[:, None], axis=-1).min(1)[ok]
  d_draw = np.linalg.norm(draws[:, :-1] - draws[:, -1:], axis=-1).min(1)[ok]
  return {'agents': int(ok.sum()), 'log': (float(d_log.mean()), float((d_log > 2).mean())),
          'draw': (float(d_draw.mean()), float((d_draw > 2).mean()))}


def _cell(values):
  v = [x for x in values if np.isfinite(x)]
  return fmt(*across_seeds(v)[:2]) if v else '–'


def main():
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--size', default='default', choices=('default', 'full', 'smoke'),
                  help="'default': configs/default.py; 'full' / 'smoke': configs/synthetic.py")
  ap.add_argument('--levers', default='base,lr2e-3,long,no_agent_head,joint,joint_diverse')
  ap.add_argument('--seeds', default='0')
  ap.add_argument('--workdir', default=os.path.join(ROOT, 'runs', 'predictor_quality'))
  ap.add_argument('--out', default=os.path.join(ROOT, 'bench', 'results',
                                                'predictor_quality.md'))
  args = ap.parse_args()
  levers = args.levers.split(',')
  for lv in levers:
    if lv not in LEVERS:
      raise SystemExit(f'unknown lever {lv!r}; known: {", ".join(LEVERS)}')
  seeds = [int(s) for s in args.seeds.split(',')]
  refs, n_val, n_true, typical = references(args.size)
  rows = []
  shown = set()              # pre-trainings with a row (levers that share one show it once)
  for lv in levers:
    runs = [run_lever(args.size, lv, s, args.workdir) for s in seeds]
    pre, total = runs[0]['steps']
    source = LEVERS[lv][1].get('pretrain_of', lv)
    if all(r.get('pretrain_metrics') for r in runs) and source not in shown:
      shown.add(source)
      rows.append([f'{source} (step {pre})', 'its pre-training, before the joint stage'
                   + ('' if source == lv else ' (shared)'), f'{pre} + 0', '–']
                  + [_cell([r['pretrain_metrics'].get(k, float('nan')) for r in runs])
                     for k in KEYS])
    rows.append([lv, LEVERS[lv][0], f'{pre} + {total - pre}',
                 _cell([r['minutes'] for r in runs])]
                + [_cell([r['metrics'].get(k, float('nan')) for r in runs]) for k in KEYS])
  for name, r in refs.items():
    rows.append([name, 'reference', '–', '–'] + [_cell([r.get(k, float('nan'))]) for k in KEYS])
  cfg = base_config(args.size)
  text = header('Predictor quality: levers against CTRV and the true distribution')
  text += (f'Config: {"configs/default.py" if args.size == "default" else "configs/synthetic.py:" + args.size}'
           f' ({cfg.input.train_scenes} training scenes, batch {cfg.batch_size}, '
           f'{cfg.train.pretrain_steps} pre-training steps, M = {cfg.eval.num_samples} DDIM '
           f'samples in {cfg.eval.ddim_steps} steps'
           + (f', each the k-means centre of {cfg.predictor.oversample} M draws'
              if cfg.predictor.oversample > 1 else '')
           + f'); seeds {seeds} (mean ± t-interval of the '
           f'seed values where more than one). minADE / minFDE over the {n_val} held-out windows '
           '(CTRV: the same windows); coverage, precision (2 m endpoint radius), diversity '
           f'ratio and energy score on the first window of {n_true} held-out scenes against '
           f'{cfg.eval.true_draws} true re-draws of the future. The true-draw floors score '
           'draws of the future against the logged one on those windows. The last two '
           'columns are the planner\'s (ours, planning against the M samples on the held-out '
           'windows): the L2 distance of its plan to the logged EV at 5 s, and the share of '
           'windows whose plan collides.\n\n')
  text += ('Columns marked (r) score the same samples against draws whose hidden junction '
           'choices (drawn 20 m before a junction, before "now", not yet acted on) are drawn '
           'again (`jaxplan.data.redraws`): the unmarked ones condition on choices the past '
           'barely shows. Columns marked (d) score them against draws that also draw every '
           'other vehicle\'s hidden driver parameters (desired speed, headway, accelerations, '
           'accepted gap) again from their prior: the (r) draws share those with the log and are '
           'narrower than the future given the past, the (d) draws ignore what the past reveals '
           'of them and are wider; the two bracket it.\n\n')
  text += table(('lever', 'what', 'steps (pre + joint)', 'train min') + COLUMNS, rows)
  text += ('\nIs the log a typical true draw? Endpoint distance of each agent (valid at the '
           f'last step everywhere) to the nearest of {cfg.eval.true_draws - 1} draws, for the '
           'log and for one more draw:\n\n')
  text += table(('draws', 'agents', 'log: mean m', 'log: > 2 m', 'a draw: mean m',
                 'a draw: > 2 m'),
                [[routes, str(t['agents']), f'{t["log"][0]:.2f}', f'{t["log"][1]:.3f}',
                  f'{t["draw"][0]:.2f}', f'{t["draw"][1]:.3f}'] for routes, t in typical.items()])
  write(args.out, text)


if __name__ == '__main__':
  main()
