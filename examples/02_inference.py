"""One inference on a dataset frame: the action chunk and the generated DA-CoT (text and parsed record).

    python examples/02_inference.py [--root /tmp/gstvla_example_data]

The policy is untrained here, so the DA-CoT text is noise; with a checkpoint, load it instead with
``GSTVLAPolicy.from_pretrained(path)`` and ``PolicyProcessorPipeline.from_pretrained(path,
config_filename="policy_preprocessor.json")`` (and "policy_postprocessor.json").
"""

import argparse

import torch
from example_data import make_dataset
from lerobot.policies.factory import make_policy, make_pre_post_processors

import lerobot_policy_gstvla  # noqa: F401  (registers the plugin)
from lerobot_gstvla.analysis.figures import single_frame_batch
from lerobot_gstvla.dacot.schema import render_text
from lerobot_gstvla.policy.configuration_gstvla import GSTVLAConfig

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--root", default="/tmp/gstvla_example_data", help="where the example dataset is written")
args = parser.parse_args()

dataset = make_dataset(args.root)
torch.manual_seed(0)
config = GSTVLAConfig.tiny(device="cpu", push_to_hub=False, stage=2)
policy = make_policy(config, ds_meta=dataset.meta).eval()  # features and stats from the dataset
preprocess, postprocess = make_pre_post_processors(config, dataset_stats=dataset.meta.stats)

frame = dataset[3]
batch = preprocess(single_frame_batch(frame))  # resize to 128 px, rescale K, tokenise the task, normalise
chunk = postprocess(policy.predict_action_chunk(batch))  # (1, chunk, 4) in the dataset's action units
print(f"task: {frame['task']!r}")
print(f"action chunk {tuple(chunk.shape)}, first action {chunk[0, 0].numpy().round(3)}")
print(f"generated DA-CoT: {policy.last_cot[0][:160]!r}")
parsed = policy.last_cot_parsed[0]
print(
    f"parsed: centroid {parsed.record.centroid}, waypoints pre-grasp {parsed.record.pre_grasp}; "
    f"missing {parsed.missing}, unreadable {parsed.failed}"
)
print(
    f"annotation: {render_text(frame['observation.dacot'].numpy(), frame['observation.dacot_valid'].numpy())}"
)
