#!/usr/bin/env bash
# Installs what dstyle-vk needs on Debian 12 (bookworm), and only what is missing.
# Idempotent; quiet when everything is already there. Must run as root (or via sudo).
#
# lavapipe comes from Mesa 25 in bookworm-backports: bookworm's own Mesa 22.3 has a
# 2 GiB heap and is ~1.5x slower. The backports suite is added to the machine's existing
# Debian apt source (the mirror address is read from that file, never written down here).
set -euo pipefail

SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi

need_pkgs=(libvulkan-dev vulkan-validationlayers libshaderc-dev glslang-dev spirv-tools
           pkg-config cmake)
# DSTYLE_COOPMAT_HW=1: also what building shaderc from source needs (the `coopmat-hw`
# feature: glslang 15 for GL_KHR_cooperative_matrix, which Debian 12's glslang 12 lacks
# and bookworm-backports does not carry; see README "Kernel tiers and the shader compiler").
if [ "${DSTYLE_COOPMAT_HW:-0}" = "1" ]; then
  need_pkgs+=(g++ python3)
fi
backport_pkgs=(mesa-vulkan-drivers)

missing=()
for p in "${need_pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
mesa_ok=0
if dpkg-query -W -f='${Status} ${Version}' mesa-vulkan-drivers 2>/dev/null \
    | grep -Eq 'install ok installed (1:)?(2[4-9]|[3-9][0-9])\.'; then
  mesa_ok=1
fi

if [ ${#missing[@]} -eq 0 ] && [ $mesa_ok -eq 1 ]; then
  exit 0
fi

# --- add bookworm-backports to the existing Debian source, if it is not there yet ---
if ! grep -rqs 'bookworm-backports' /etc/apt/sources.list /etc/apt/sources.list.d/; then
  uri=""
  if [ -f /etc/apt/sources.list.d/debian.sources ]; then
    # deb822: the URIs line of the stanza whose Suites contain plain "bookworm"
    uri=$(awk '/^URIs:/{u=$2} /^Suites:/{ for(i=2;i<=NF;i++) if($i=="bookworm") {print u; exit} }' \
          /etc/apt/sources.list.d/debian.sources)
  fi
  if [ -z "$uri" ] && [ -f /etc/apt/sources.list ]; then
    uri=$(awk '$1=="deb" && $3=="bookworm" {print $2; exit}' /etc/apt/sources.list)
  fi
  if [ -z "$uri" ]; then
    echo "setup: cannot find the Debian bookworm apt source to derive a backports entry from" >&2
    exit 1
  fi
  echo "setup: adding bookworm-backports from $uri"
  printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
    "$uri" | $SUDO tee /etc/apt/sources.list.d/dstyle-backports.sources >/dev/null
fi

export DEBIAN_FRONTEND=noninteractive
echo "setup: installing ${missing[*]} ${backport_pkgs[*]} (Mesa from bookworm-backports)"
$SUDO apt-get update -qq
if [ ${#missing[@]} -gt 0 ]; then
  $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi
if [ $mesa_ok -eq 0 ]; then
  $SUDO apt-get install -y -qq --no-install-recommends -t bookworm-backports \
    mesa-vulkan-drivers >/dev/null
fi
echo "setup: done"
