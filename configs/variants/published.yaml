# The experiment variants behind the committed summaries under results/: each the experiment, its profile and
# the --set overrides exactly as the summary's command recorded them. `veritas experiment variants` lists them
# (and whether today's profile still gives the config the summary recorded); `veritas experiment variant NAME`
# runs one. Write your own in another file of this folder.

data-scaling-generalist:
  description: data-scaling on the generalist, development split
  experiment: data-scaling
  config: configs/generalist.yaml
  set:
  - flywheel.action_labels=denoised
  - experiments.data_sizes=[20,30,50,100]
  - experiments.scaling_collect_per_task=500
  result: results/data-scaling-generalist.json
data-scaling-specialist:
  description: data-scaling on the specialist (paper scale), development split
  experiment: data-scaling
  config: configs/paper.yaml
  set:
  - name=specialist
  - steer.n=8
  - experiments.data_sizes=[20]
  result: results/data-scaling-specialist.json
data-scaling-generalist-k20-executed-labels:
  description: data-scaling on the generalist, development split
  experiment: data-scaling
  config: configs/generalist.yaml
  set:
  - experiments.data_sizes=[20]
  - experiments.scaling_collect_per_task=100
  result: results/extra/data-scaling-generalist-k20-executed-labels.json
finetune-recipes-quickstart-collect25:
  description: finetune-recipes on the quickstart specialist, development split
  experiment: finetune-recipes
  config: configs/quickstart.yaml
  set:
  - evaluate.episodes_per_task=50
  - rollout.episodes_per_task=25
  - experiments.finetune_recipes=[config]
  result: results/extra/finetune-recipes-quickstart-collect25.json
rounds-generalist-executed-labels:
  description: rounds on the generalist, development split
  experiment: rounds
  config: configs/generalist.yaml
  result: results/extra/rounds-generalist-executed-labels.json
verifiers-pixels-20-demos-per-pair:
  description: verifiers on the camera-first generalist, development split
  experiment: verifiers
  config: configs/pixels.yaml
  set:
  - experiments.verifiers=[base,veritas,oracle_lookahead]
  - experiments.vgps=false
  - experiments.robomonkey=false
  - experiments.foresight=false
  result: results/extra/verifiers-pixels-20-demos-per-pair.json
finetune-recipes-quickstart:
  description: finetune-recipes on the quickstart specialist, development split
  experiment: finetune-recipes
  config: configs/quickstart.yaml
  set:
  - evaluate.episodes_per_task=50
  - experiments.finetune_recipes=[config,strong,paper,strong-no-replay,strong-all-choices,strong-chosen]
  result: results/finetune-recipes-quickstart.json
n-sweep-generalist-foresight:
  description: n-sweep on the generalist, development split
  experiment: n-sweep
  config: configs/generalist.yaml
  set:
  - name=generalist-foresight
  - verifier.name=foresight
  - verifier.params.model=learned/foresight-de5230bb99ed655b.pt
  - experiments.n_values=[1,2,4,8,16]
  result: results/n-sweep-generalist-foresight.json
n-sweep-generalist-test:
  description: n-sweep on the generalist, test split
  experiment: n-sweep
  config: configs/generalist.yaml
  set:
  - name=generalist-test
  - evaluate.split=test
  - verifier.name=counterfactual
  - verifier.params.model=learned/counterfactual-bb1c6d56c9374936.pt
  - experiments.n_values=[1,16,32]
  result: results/n-sweep-generalist-test.json
n-sweep-paper-foresight:
  description: n-sweep on the specialist (paper scale), development split
  experiment: n-sweep
  config: configs/paper.yaml
  set:
  - name=paper-foresight
  - verifier.name=foresight
  - verifier.params.model=learned/foresight-0b294d46bbf62b87.pt
  - experiments.n_values=[1,2,4,8,16]
  - verifier.audit=true
  result: results/n-sweep-paper-foresight.json
n-sweep-pixels-informative:
  description: n-sweep on the camera-first generalist, development split
  experiment: n-sweep
  config: configs/pixels.yaml
  set:
  - name=pixels-informative
  - verifier.params.preset=informative
  - experiments.n_values=[1,2,4,8,16]
  result: results/n-sweep-pixels-informative.json
n-sweep-specialist-test:
  description: n-sweep on the specialist (paper scale), test split
  experiment: n-sweep
  config: configs/paper.yaml
  set:
  - name=specialist-test
  - evaluate.split=test
  - verifier.name=counterfactual
  - verifier.params.model=learned/counterfactual-f78ac39b911b1351.pt
  - experiments.n_values=[1,4,16,32]
  result: results/n-sweep-specialist-test.json
rounds-generalist-rounds-student-labelled:
  description: rounds on the generalist, test split
  experiment: rounds
  config: configs/generalist.yaml
  set:
  - name=generalist-rounds-student-labelled
  - evaluate.split=test
  - verifier.name=counterfactual
  - flywheel.evaluate_steered=false
  - flywheel.rounds=1
  result: results/rounds-generalist-rounds-student-labelled.json
rounds-generalist-rounds-student:
  description: rounds on the generalist, test split
  experiment: rounds
  config: configs/generalist.yaml
  set:
  - name=generalist-rounds-student
  - evaluate.split=test
  - verifier.name=counterfactual
  - flywheel.evaluate_steered=false
  result: results/rounds-generalist-rounds-student.json
rounds-generalist:
  description: rounds on the generalist, development split
  experiment: rounds
  config: configs/generalist.yaml
  set:
  - flywheel.action_labels=denoised
  result: results/rounds-generalist.json
rounds-pixels-best:
  description: rounds on the camera-first generalist, development split
  experiment: rounds
  config: configs/pixels.yaml
  set:
  - name=pixels-best
  - flywheel.rounds=1
  - flywheel.evaluate_steered=false
  - verifier.params.preset=informative
  result: results/rounds-pixels-best.json
rounds-pixels:
  description: rounds on the camera-first generalist, development split
  experiment: rounds
  config: configs/pixels.yaml
  set:
  - flywheel.evaluate_steered=false
  result: results/rounds-pixels.json
rounds-specialist:
  description: rounds on the specialist (paper scale), development split
  experiment: rounds
  config: configs/paper.yaml
  set:
  - name=specialist
  - steer.n=8
  result: results/rounds-specialist.json
verifiers-diffusion:
  description: verifiers on LeRobot's diffusion policy, development split
  experiment: verifiers
  config: configs/diffusion.yaml
  set:
  - experiments.vgps=false
  - experiments.robomonkey=false
  - experiments.foresight=false
  result: results/verifiers-diffusion.json
verifiers-generalist-heldout:
  description: verifiers on the generalist, development split
  experiment: verifiers
  config: configs/generalist.yaml
  set:
  - name=generalist-heldout
  - pretrain.corpus.evaluation_tasks=held_out
  - experiments.verifiers=[base]
  - experiments.vgps=false
  - experiments.robomonkey=false
  - experiments.foresight=false
  - experiments.audit=false
  result: results/verifiers-generalist-heldout.json
verifiers-generalist-test:
  description: verifiers on the generalist, test split
  experiment: verifiers
  config: configs/generalist.yaml
  set:
  - name=generalist-test
  - evaluate.split=test
  - steer.n=8
  - experiments.verifiers=[base,"veritas:audit=false",oracle_lookahead]
  - experiments.counterfactual=true
  - experiments.vgps=false
  - experiments.robomonkey=false
  - experiments.foresight_audit=false
  - experiments.counterfactual_rules=[conservative]
  - experiments.counterfactual_ablations=[foresight]
  result: results/verifiers-generalist-test.json
verifiers-generalist:
  description: verifiers on the generalist, development split
  experiment: verifiers
  config: configs/generalist.yaml
  result: results/verifiers-generalist.json
verifiers-paper-n5:
  description: verifiers on the specialist (paper scale), development split
  experiment: verifiers
  config: configs/paper.yaml
  set:
  - name=paper-n5
  - experiments.verifiers=[base,veritas,"veritas:preset=informative",oracle_lookahead]
  - experiments.vgps=false
  - experiments.robomonkey=false
  result: results/verifiers-paper-n5.json
verifiers-paper-n8:
  description: verifiers on the specialist (paper scale), development split
  experiment: verifiers
  config: configs/paper.yaml
  set:
  - name=paper-n8
  - steer.n=8
  result: results/verifiers-paper-n8.json
verifiers-pixels-80:
  description: verifiers on the camera-first generalist, development split
  experiment: verifiers
  config: configs/pixels.yaml
  set:
  - pretrain.corpus.demos_per_pair=80
  - name=pixels-80
  - experiments.verifiers=[base,veritas]
  - experiments.vgps=false
  - experiments.robomonkey=false
  - experiments.foresight=false
  result: results/verifiers-pixels-80.json
verifiers-pixels-informative-parts:
  description: verifiers on the camera-first generalist, development split
  experiment: verifiers
  config: configs/pixels.yaml
  set:
  - name=pixels-informative-parts
  - rollout.episodes_per_task=50
  - experiments.verifiers=[base,"veritas:gripper_gate=true,hold_check=true,audit=false","veritas:preset=informative,gripper_gate=false,hold_check=false,audit=false"]
  - experiments.vgps=false
  - experiments.robomonkey=false
  - experiments.foresight=false
  - experiments.audit=false
  result: results/verifiers-pixels-informative-parts.json
verifiers-pixels-seed1:
  description: verifiers on the camera-first generalist, development split
  experiment: verifiers
  config: configs/pixels.yaml
  set:
  - seed=1
  - name=pixels-seed1
  - rollout.episodes_per_task=50
  - experiments.verifiers=[base]
  - experiments.vgps=false
  - experiments.robomonkey=false
  - experiments.foresight=false
  - experiments.foresight_audit=false
  - experiments.counterfactual=false
  result: results/verifiers-pixels-seed1.json
verifiers-pixels-shift4:
  description: verifiers on the camera-first generalist, development split
  experiment: verifiers
  config: configs/pixels.yaml
  set:
  - pretrain.image_shift_px=4
  - name=pixels-shift4
  - rollout.episodes_per_task=50
  - experiments.verifiers=[base,veritas,"veritas:preset=informative,audit=false",oracle_lookahead]
  - experiments.vgps=false
  - experiments.robomonkey=false
  - experiments.foresight=false
  - experiments.foresight_audit=false
  - experiments.counterfactual=false
  result: results/verifiers-pixels-shift4.json
verifiers-pixels-test:
  description: verifiers on the camera-first generalist, test split
  experiment: verifiers
  config: configs/pixels.yaml
  set:
  - name=pixels-test
  - evaluate.split=test
  - experiments.verifiers=[base,"veritas:audit=false","veritas:preset=informative,audit=false"]
  - experiments.vgps=false
  - experiments.robomonkey=false
  - experiments.foresight=false
  - experiments.audit=false
  result: results/verifiers-pixels-test.json
verifiers-pixels:
  description: verifiers on the camera-first generalist, development split
  experiment: verifiers
  config: configs/pixels.yaml
  set:
  - rollout.episodes_per_task=50
  - experiments.verifiers=[base,veritas,"veritas:preset=informative,audit=false",oracle_lookahead]
  - experiments.vgps=false
  - experiments.robomonkey=false
  - experiments.foresight_audit=false
  - experiments.counterfactual=true
  - experiments.counterfactual_rules=[conservative]
  - experiments.counterfactual_ablations=[]
  result: results/verifiers-pixels.json
verifiers-specialist-dev:
  description: verifiers on the specialist (paper scale), development split
  experiment: verifiers
  config: configs/paper.yaml
  set:
  - name=specialist-dev
  - steer.n=8
  - experiments.verifiers=[base]
  - experiments.counterfactual=true
  - experiments.vgps=false
  - experiments.robomonkey=false
  - experiments.foresight=false
  - experiments.audit=false
  - experiments.counterfactual_rules=[conservative,argmax,lcb]
  - evaluate.episodes_per_task=24
  result: results/verifiers-specialist-dev.json
verifiers-specialist-test:
  description: verifiers on the specialist (paper scale), test split
  experiment: verifiers
  config: configs/paper.yaml
  set:
  - name=specialist-test
  - evaluate.split=test
  - steer.n=8
  - experiments.verifiers=[base,"veritas:audit=false",oracle_lookahead]
  - experiments.counterfactual=true
  - experiments.vgps=false
  - experiments.robomonkey=false
  - experiments.foresight_audit=false
  - experiments.counterfactual_rules=[conservative]
  - experiments.counterfactual_ablations=[foresight]
  result: results/verifiers-specialist-test.json
verifiers-specialist:
  description: verifiers on the specialist (paper scale), development split
  experiment: verifiers
  config: configs/paper.yaml
  set:
  - name=specialist
  - steer.n=8
  - experiments.verifiers=[base,veritas,oracle_lookahead]
  - experiments.vgps=false
  - experiments.robomonkey=false
  - experiments.foresight=false
  - experiments.audit=false
  result: results/verifiers-specialist.json
finetune-recipes-quickstart-test:
  description: the quickstart's fine-tuning recipe (strong-interpolated) and strong, the one it replaced, on round 1's collection, reported once on the test split
  experiment: finetune-recipes
  config: configs/quickstart.yaml
  set:
  - name=quickstart-test
  - evaluate.split=test
  - evaluate.episodes_per_task=50
  - experiments.finetune_recipes=[config,strong]
  result: results/finetune-recipes-quickstart-test.json
verifiers-generalist-base-check:
  description: the shipped generalist base (pretrain-59e51fa3beb12996) unsteered on the test split
  experiment: verifiers
  config: configs/generalist.yaml
  set:
  - name=generalist-base-check
  - evaluate.split=test
  - experiments.verifiers=[base]
  - experiments.vgps=false
  - experiments.robomonkey=false
  - experiments.foresight=false
  - experiments.audit=false
  result: results/verifiers-generalist-base-check.json
