"""The tiny CoPDT configuration and synthetic multi-task data of the pipeline tests, and the one pretrained
model that tests/test_pipeline_policy.py, tests/test_finetune.py and the resume test share (conftest's
session fixtures `tiny_data_files` / `tiny_trained`: one training a test worker instead of three)."""

import pathlib

from copdt_jax import config as C
from copdt_jax import dsrl_io
from copdt_jax.synthetic import synthetic_task

TASKS = [("A1", "A", 6, 2), ("A2", "A", 6, 2), ("B1", "B", 4, 3)]


def tiny_cfg(steps=100, lr=1e-3):
    opt = C.OptimConfig(learning_rate=lr, warmup_steps=10)
    return C.CoPDTConfig(
        codec=C.CodecConfig(state_dim=4, action_dim=2, hidden=(32,), steps=steps, batch_size=64, optim=opt),
        prompt=C.PromptConfig(z_dim=4, encoder_hidden=(32,), decoder_hidden=(32,), prompt_len=30,
                              prompts_per_task=2, steps=steps, batch_size=32, optim=opt),
        cprtg=C.CPRTGConfig(state_head_dim=8, state_head_hidden=(16,), hidden=(32,)),
        dt=C.DTConfig(embed_dim=32, num_layers=1, num_heads=2, context_len=5, state_head_dim=8,
                      state_head_hidden=(16,), action_head_dim=4, action_head_hidden=(16,), action_out_hidden=(16,),
                      max_timestep=40, steps=2 * steps, batch_size=16, optim=opt),
        deploy=C.DeployConfig(num_rtg_samples=64),
        updates_per_call=50)


def write_data(d, tasks=TASKS, episode_length: int = 40, n_traj: int = 24) -> list[str]:
    """Synthetic DSRL files, one per task of `tasks` ((task, env group, obs_dim, act_dim); n_traj
    trajectories of episode_length steps each), in the directory `d` (made if missing); returns their paths."""
    d = pathlib.Path(d)
    d.mkdir(parents=True, exist_ok=True)
    files = []
    for i, (task, group, obs, act) in enumerate(tasks):
        const, data = synthetic_task(i, task, group, obs, act, episode_length, n_traj)
        files.append(str(dsrl_io.write_dataset(d / f"{task}.hdf5", data, const)))
    return files
