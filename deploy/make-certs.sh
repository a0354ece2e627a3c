#!/usr/bin/env bash
# Make the certificates of a two-site mmt deployment with the openssl command line tool.
#
#   deploy/make-certs.sh [--input-host NAME] [--avatar-host NAME] [--days N] OUT_DIR
#
# Writes into OUT_DIR (created if needed, mode 0700):
#   ca.pem, ca.key                  the deployment's own CA (keep ca.key offline: it is only needed to
#                                   issue certificates; no host needs it)
#   input-router.{pem,key}          CN mmt-input-router,  server+client, SAN DNS:<input host>
#   avatar-router.{pem,key}         CN mmt-avatar-router, server+client, SAN DNS:<avatar host>
#   input-station.{pem,key}         CN mmt-input-station,  client
#   avatar-station.{pem,key}        CN mmt-avatar-station, client
#   netem.{pem,key}                 CN mmt-netem (the relay; issue it only if you run the relay layout)
#
# The common names are what the routers' access control matches (deploy/zenoh/*.json5); the router
# names must be the host names the other side connects to (verify_name_on_connect). Keys are P-256
# (PKCS#8, unencrypted, mode 0600): Zenoh reads them without a passphrase. An existing ca.pem/ca.key in
# OUT_DIR is reused, so more certificates can be issued later under the same CA.
set -euo pipefail

input_host=input.mmt.example
avatar_host=avatar.mmt.example
days=825
usage() { sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
while [[ $# -gt 0 ]]; do
  case "$1" in
    --input-host) input_host=$2; shift 2 ;;
    --avatar-host) avatar_host=$2; shift 2 ;;
    --days) days=$2; shift 2 ;;
    -h|--help) usage ;;
    -*) echo "make-certs: unknown option $1" >&2; usage ;;
    *) break ;;
  esac
done
[[ $# -eq 1 ]] || usage
out=$1
command -v openssl >/dev/null || { echo "make-certs: openssl not found" >&2; exit 3; }
mkdir -p "$out"
chmod 700 "$out"
umask 077

san() {  # a host name or IP literal as a subjectAltName entry
  if [[ $1 =~ ^[0-9.]+$ || $1 == *:* ]]; then echo "IP:$1"; else echo "DNS:$1"; fi
}

if [[ ! -f $out/ca.pem || ! -f $out/ca.key ]]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
    -keyout "$out/ca.key" -out "$out/ca.pem" -days "$days" -subj "/CN=mmt deployment CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
fi

leaf() {  # file-stem common-name extended-key-usage [subjectAltName]
  local stem=$1 cn=$2 eku=$3 alt=${4:-}
  local ext
  ext=$(mktemp)
  {
    echo "basicConstraints=critical,CA:FALSE"
    echo "keyUsage=critical,digitalSignature"
    echo "extendedKeyUsage=$eku"
    [[ -n $alt ]] && echo "subjectAltName=$alt"
  } >"$ext"
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
    -keyout "$out/$stem.key" -out "$out/$stem.csr" -subj "/CN=$cn" 2>/dev/null
  openssl x509 -req -in "$out/$stem.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
    -set_serial "0x$(openssl rand -hex 12)" -days "$days" -extfile "$ext" -out "$out/$stem.pem" 2>/dev/null
  rm -f "$ext" "$out/$stem.csr"
  chmod 600 "$out/$stem.key"
  chmod 644 "$out/$stem.pem"
}

leaf input-router mmt-input-router serverAuth,clientAuth "$(san "$input_host")"
leaf avatar-router mmt-avatar-router serverAuth,clientAuth "$(san "$avatar_host")"
leaf input-station mmt-input-station clientAuth
leaf avatar-station mmt-avatar-station clientAuth
leaf netem mmt-netem clientAuth
chmod 644 "$out/ca.pem"
echo "certificates in $out (CA key: $out/ca.key; move it off the hosts)"
