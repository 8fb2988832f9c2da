# Your VLM: the quickstart, steered by the paper's pixel-trace verifier in its best measured form (the informative
# preset: docs/verifiers.md), with every waypoint trace drawn by an OpenAI-compatible chat-completions endpoint.
# The key is read from the environment variable named by planner.api_key_env and never written anywhere:
#   VERITAS_VLM_API_KEY=sk-... veritas flywheel -c configs/vlm.yaml --set planner.base_url=https://api.openai.com/v1 \
#       --set planner.model=gpt-4o
# Replies are cached under <data root>/vlm_cache (keyed by model, prompt version, image and instruction).
extends: quickstart.yaml
name: vlm
description: The quickstart with the pixel-trace verifier (informative preset) and a VLM endpoint drawing every trace.
planner:
  kind: openai
  base_url: https://api.openai.com/v1
  model: gpt-4o
  api_key_env: VERITAS_VLM_API_KEY
verifier:
  name: veritas
  params:
    preset: informative
