"""Dialog-guided Task Completion examples: Contextual Routing, Action Execution, Visual Grounding.

Each formatter turns one `SimBotInstance` (emma_jax.data.sources.simbot) and the features of
its frames into a `DownstreamExample`: an `EncodedExample` for `collate`, the source and target
strings (byte-for-byte the original's, reference §4/§6), and what the sampler and evaluator
need. The rules that the reference leaves open (CR labels, mask -> box -> visual token) follow
the original's dataset code and are written down in docs/downstream.md.

Frames are numbered as the original numbers them: `<frame_token_k>`, k = 1.. over the frames
of the example in order (AE: one frame per action, the action's target frame), and
`<vis_token_n>`, n = 1.. restarting in every frame.

The package: `prompts` (the original's prompts and source texts), `common` (the example type,
frames -> arrays, negatives, the encoded tail), one module per task (`routing`, `action`,
`grounding`), the instruction augmentations (`paraphrase` for synthetic instructions,
`high_level` for CDF keys, `instructions` choosing per task), `synthetic` (generated rows in the original's schema) and `settings` (a run's
defaults, the weighted sampler). Import the names from here.
"""

from emma_jax.data.tasks.downstream.action import (
    action_group,
    action_phrase,
    action_prefixes,
    action_target_text,
    format_action_execution,
    mask_past_action_labels,
)
from emma_jax.data.tasks.downstream.common import (
    ACTION_TASK,
    GROUNDING_TASK,
    IOU_THRESHOLD,
    ROUTING_TASK,
    DownstreamExample,
    Tokenizer,
    match_region,
    past_actions_end,
    sample_negative_frame,
    shuffle_regions,
    visual_arrays,
)
from emma_jax.data.tasks.downstream.grounding import format_visual_grounding, grounding_object
from emma_jax.data.tasks.downstream.high_level import HighLevelInstructions, decode_key
from emma_jax.data.tasks.downstream.instructions import InstructionWriter
from emma_jax.data.tasks.downstream.paraphrase import ObjectAttributes, Paraphraser
from emma_jax.data.tasks.downstream.prompts import (
    ACTION_PROMPT,
    ACTION_PROMPTS,
    EMPTY_INVENTORY,
    GROUNDING_PROMPT,
    GROUNDING_PROMPTS,
    MAX_TEXT_TOKENS,
    ONE_MATCH,
    ROUTING_PROMPT,
    action_source_text,
    choose_clarification,
    clarification_text,
    draw_prompt,
    format_instruction,
    grounding_source_text,
    routing_source_text,
)
from emma_jax.data.tasks.downstream.routing import format_contextual_routing, routing_intent, routing_target
from emma_jax.data.tasks.downstream.settings import downstream_settings, example_weights
from emma_jax.data.tasks.downstream.synthetic import (
    synthetic_names,
    synthetic_simbot_example,
    synthetic_simbot_frame,
)

__all__ = [
    "ACTION_PROMPT",
    "ACTION_PROMPTS",
    "ACTION_TASK",
    "DownstreamExample",
    "EMPTY_INVENTORY",
    "GROUNDING_PROMPT",
    "GROUNDING_PROMPTS",
    "GROUNDING_TASK",
    "HighLevelInstructions",
    "InstructionWriter",
    "IOU_THRESHOLD",
    "MAX_TEXT_TOKENS",
    "ONE_MATCH",
    "ObjectAttributes",
    "Paraphraser",
    "ROUTING_PROMPT",
    "ROUTING_TASK",
    "Tokenizer",
    "action_group",
    "action_phrase",
    "action_prefixes",
    "action_source_text",
    "action_target_text",
    "choose_clarification",
    "clarification_text",
    "decode_key",
    "downstream_settings",
    "draw_prompt",
    "example_weights",
    "format_action_execution",
    "format_contextual_routing",
    "format_instruction",
    "format_visual_grounding",
    "grounding_object",
    "grounding_source_text",
    "mask_past_action_labels",
    "match_region",
    "past_actions_end",
    "routing_intent",
    "routing_source_text",
    "routing_target",
    "sample_negative_frame",
    "shuffle_regions",
    "synthetic_names",
    "synthetic_simbot_example",
    "synthetic_simbot_frame",
    "visual_arrays",
]
