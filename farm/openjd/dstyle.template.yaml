# dstyle-vk as an Open Job Description job (Deadline Cloud and other OpenJD runners):
# one task per manifest entry (docs: README "Render farms").
#
#   openjd run farm/openjd/dstyle.template.yaml --job-param Manifest=$PWD/manifest.json \
#       --job-param Tasks=0-$(( $(dstyle-vk batch --count manifest.json) - 1 ))
#
# Each task runs `dstyle-vk batch MANIFEST --task N --progress openjd`: progress as
# `openjd_progress:` / `openjd_status:` lines, a failure as `openjd_fail:`. Cancelling a
# task sends SIGTERM first (NOTIFY_THEN_TERMINATE): dstyle-vk checkpoints within the
# notice period and a rerun of the task resumes (`--resume auto` semantics); a finished
# entry exits 0 at once.
specificationVersion: 'jobtemplate-2023-09'
name: dstyle-vk batch
parameterDefinitions:
  - name: Manifest
    type: PATH
    objectType: FILE
    dataFlow: IN
    description: The batch manifest (JSON; see the README).
  - name: Tasks
    type: STRING
    default: '0'
    description: Manifest entries to run, as a range (0-based; `dstyle-vk batch --count MANIFEST` gives their number).
  - name: DstyleVk
    type: STRING
    default: dstyle-vk
    description: The dstyle-vk executable.
steps:
  - name: Stylise
    parameterSpace:
      taskParameterDefinitions:
        - name: Index
          type: INT
          range: '{{Param.Tasks}}'
    script:
      actions:
        onRun:
          command: '{{Param.DstyleVk}}'
          args: ['batch', '{{Param.Manifest}}', '--task', '{{Task.Param.Index}}', '--progress', 'openjd']
          cancelation:
            mode: NOTIFY_THEN_TERMINATE
            notifyPeriodInSeconds: 120
