# hadolint configuration (picked up automatically from the repository root).
# CI runs: hadolint --failure-threshold warning Dockerfile  (see .ci/lint-deploy.sh)
failure-threshold: warning
# No rule is ignored. The runtime stage installs no apt packages (see Dockerfile header), so
# DL3008 ("pin versions in apt-get install") does not arise. If an apt-get install is ever added,
# either pin versions (pkg=1.2.3-1) or add DL3008 here with the reason: bookworm point releases
# replace old versions on the mirror, so exact pins would break rebuilds.
ignored: []
trustedRegistries:
  - docker.io
