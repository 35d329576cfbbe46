specificationVersion: jobtemplate-2023-09
name: "MagicClay wedge {{Param.Seeds}}"
description: >
  Runs one `magicclay-usd edit` per seed into OutputDir/candidates/seed-N.usda (a new shot
  layer over the untouched StagePath), then `magicclay-usd collect` gathers the candidates
  into OutputDir/collected.usda: the edited model gets a variant set `magicclayCandidate`
  with one variant `seed_N` per seed, and OutputDir/collected.contact-sheet.png shows the
  previews. Workers need bash and magicclay-usd (see docs/farm.md).

parameterDefinitions:
  - name: StagePath
    type: PATH
    objectType: FILE
    dataFlow: IN
    description: The USD stage to edit. Never modified; every seed writes its own shot layer.
    userInterface:
      control: CHOOSE_INPUT_FILE
      label: Stage
      groupLabel: Input
      fileFilters:
        - label: USD stages
          patterns: ["*.usd", "*.usda", "*.usdc", "*.usdz"]
  - name: Prim
    type: STRING
    default: ""
    description: Mesh prim to edit, e.g. /Spot/Mesh. Empty for the only mesh on the stage.
    userInterface:
      groupLabel: Input
  - name: Selection
    type: STRING
    default: ""
    description: GeomSubset naming the region to edit. Empty for the magicclay:selection family.
    userInterface:
      groupLabel: Input
  - name: Prompt
    type: STRING
    default: ""
    description: Text prompt for score-distillation guidance (with ModelDir, or the bundled shape prior without). Leave empty when ReferencePath is set.
    userInterface:
      control: LINE_EDIT
      groupLabel: Guidance
  - name: ModelDir
    type: PATH
    objectType: DIRECTORY
    dataFlow: IN
    default: ""
    description: Local diffusers model folder used with Prompt (workers have no internet).
    userInterface:
      control: CHOOSE_DIRECTORY
      label: Model folder
      groupLabel: Guidance
  - name: ReferencePath
    type: PATH
    objectType: FILE
    dataFlow: IN
    default: ""
    description: Reference shape (mesh or stage) for reference guidance. Leave empty when Prompt is set.
    userInterface:
      control: CHOOSE_INPUT_FILE
      label: Reference
      groupLabel: Guidance
  - name: Guidance
    type: STRING
    default: ""
    description: >
      A guidance backend registered under the magicclay.guidance entry points (a studio's own),
      installed on the workers. Prompt, when set, goes to it too; leave ModelDir and
      ReferencePath empty.
    userInterface:
      control: LINE_EDIT
      groupLabel: Guidance
  - name: GuidanceOptions
    type: STRING
    default: ""
    description: 'Keyword arguments of the Guidance backend, KEY=VALUE separated by ";" (so no value holds one), e.g. "strength=2;style=clay".'
    userInterface:
      control: LINE_EDIT
      label: Guidance options
      groupLabel: Guidance
  - name: Preset
    type: STRING
    default: ""
    allowedValues: ["", draft, final]
    description: 'A named schedule under Config, Iterations and Resolution (docs/cli.md): draft is 200 iterations at 64² with a CPU-sized field; final, the default when empty, the paper''s 10,000 at 512².'
    userInterface:
      control: DROPDOWN_LIST
      groupLabel: Optimization
  - name: Iterations
    type: INT
    default: 0
    minValue: 0
    description: Optimization steps per seed; 0 keeps magicclay-usd's default.
    userInterface:
      groupLabel: Optimization
  - name: Resolution
    type: INT
    default: 0
    minValue: 0
    description: Mesh render size in pixels (the SDF render is capped by it too); 0 keeps magicclay-usd's default.
    userInterface:
      groupLabel: Optimization
  - name: Config
    type: PATH
    objectType: FILE
    dataFlow: IN
    default: ""
    description: Optional TOML file overriding any EditConfig field (docs/cli.md); Iterations and Resolution win over it.
    userInterface:
      control: CHOOSE_INPUT_FILE
      label: Settings file
      groupLabel: Optimization
      fileFilters:
        - label: TOML
          patterns: ["*.toml"]
  - name: Seeds
    type: STRING
    default: "1-3"
    minLength: 1
    description: 'Seeds to wedge, one task each: an Open Job Description range such as "1-3" or "1,5,9".'
    userInterface:
      groupLabel: Optimization
  - name: Device
    type: STRING
    default: auto
    allowedValues: [auto, cpu, cuda]
    userInterface:
      control: DROPDOWN_LIST
      groupLabel: Optimization
  - name: OutputDir
    type: PATH
    objectType: DIRECTORY
    dataFlow: OUT
    description: Receives candidates/ (shot layers, reports, previews), collected.usda and the contact sheet.
    userInterface:
      control: CHOOSE_DIRECTORY
      label: Output folder
      groupLabel: Output
  - name: MagicClayUsd
    type: STRING
    default: magicclay-usd
    minLength: 1
    description: The magicclay-usd executable on the workers (a name on PATH or an absolute path).
    userInterface:
      groupLabel: Worker

steps:
  - name: Wedge
    parameterSpace:
      taskParameterDefinitions:
        - name: Seed
          type: INT
          range: "{{Param.Seeds}}"
    script:
      embeddedFiles:
        - name: Edit
          type: TEXT
          runnable: true
          data: |
            #!/usr/bin/env bash
            # Values arrive as arguments, never spliced into this text, so any prompt is safe.
            set -euo pipefail
            exe=$1 stage=$2 prim=$3 selection=$4 prompt=$5 model=$6 reference=$7
            iterations=$8 resolution=$9 config=${10} seed=${11} device=${12} out=${13}
            guidance=${14} guidance_options=${15} preset=${16}
            candidates="$out/candidates"
            args=(edit "$stage" --seed "$seed" --device "$device" --output "$candidates/seed-$seed.usda"
                  --json "$candidates/seed-$seed.json" --preview "$candidates/seed-$seed/")
            if [[ -n $guidance ]]; then
              if [[ -n $model || -n $reference ]]; then
                echo "magicclay wedge: Guidance takes no ModelDir or ReferencePath" >&2; exit 2
              fi
              args+=(--guidance "$guidance")
              [[ -n $prompt ]] && args+=(--prompt "$prompt")
              IFS=';' read -r -a options <<< "$guidance_options"
              for option in "${options[@]}"; do
                [[ -n $option ]] && args+=(--guidance-option "$option")
              done
            elif [[ -n $guidance_options ]]; then
              echo "magicclay wedge: GuidanceOptions needs Guidance" >&2; exit 2
            elif [[ -n $model && -z $prompt ]]; then
              echo "magicclay wedge: ModelDir needs Prompt" >&2; exit 2
            elif [[ -n $prompt && -n $reference ]]; then
              echo "magicclay wedge: set Prompt or ReferencePath, not both" >&2; exit 2
            elif [[ -n $prompt && -n $model ]]; then
              args+=(--prompt "$prompt" --model "$model")
            elif [[ -n $prompt ]]; then
              args+=(--prompt "$prompt")
            elif [[ -n $reference ]]; then
              args+=(--reference "$reference")
            else
              echo "magicclay wedge: set Prompt (with ModelDir) or ReferencePath" >&2; exit 2
            fi
            [[ -n $prim ]] && args+=(--prim "$prim")
            [[ -n $selection ]] && args+=(--selection "$selection")
            [[ -n $preset ]] && args+=(--preset "$preset")
            (( iterations > 0 )) && args+=(--iterations "$iterations")
            (( resolution > 0 )) && args+=(--resolution "$resolution")
            [[ -n $config ]] && args+=(--config "$config")
            # --resume continues a checkpoint of this exact run (a preempted or retried task) and
            # starts afresh when there is none, so every attempt of a task passes it.
            args+=(--resume)
            mkdir -p "$candidates"
            exec "$exe" "${args[@]}"
      actions:
        onRun:
          command: bash
          args:
            - "{{Task.File.Edit}}"
            - "{{Param.MagicClayUsd}}"
            - "{{Param.StagePath}}"
            - "{{Param.Prim}}"
            - "{{Param.Selection}}"
            - "{{Param.Prompt}}"
            - "{{Param.ModelDir}}"
            - "{{Param.ReferencePath}}"
            - "{{Param.Iterations}}"
            - "{{Param.Resolution}}"
            - "{{Param.Config}}"
            - "{{Task.Param.Seed}}"
            - "{{Param.Device}}"
            - "{{Param.OutputDir}}"
            - "{{Param.Guidance}}"
            - "{{Param.GuidanceOptions}}"
            - "{{Param.Preset}}"
          # SIGTERM first: magicclay-usd checkpoints and exits 4, and the retry resumes.
          cancelation:
            mode: NOTIFY_THEN_TERMINATE
            notifyPeriodInSeconds: 60

  - name: Collect
    dependencies:
      - dependsOn: Wedge
    script:
      embeddedFiles:
        - name: Collect
          type: TEXT
          runnable: true
          data: |
            #!/usr/bin/env bash
            set -euo pipefail
            exe=$1 prim=$2 out=$3
            args=(collect "$out/collected.usda" --candidates "$out/candidates")
            [[ -n $prim ]] && args+=(--prim "$prim")
            exec "$exe" "${args[@]}"
      actions:
        onRun:
          command: bash
          args:
            - "{{Task.File.Collect}}"
            - "{{Param.MagicClayUsd}}"
            - "{{Param.Prim}}"
            - "{{Param.OutputDir}}"
