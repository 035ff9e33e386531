#!/bin/sh
# Throwaway TLS material for the Zenoh TLS example (deploy/zenoh/tls-router.json5, tls-client.json5):
# a self-signed CA and a router certificate signed by it, EC P-256, valid 365 days.
#
#   sh deploy/zenoh/make-certs.sh OUTDIR [ROUTER_HOST_OR_IP ...]
#
# writes OUTDIR/ca.pem (give to every client), OUTDIR/router.pem + OUTDIR/router-key.pem (router only;
# keep the key private) and OUTDIR/ca-key.pem (keep offline; only needed to sign more certificates).
# The router certificate is valid for localhost, 127.0.0.1 and every ROUTER_HOST_OR_IP given: clients
# check that the host in their tls/HOST:PORT endpoint is one of these names.
set -eu
out=${1:?usage: sh deploy/zenoh/make-certs.sh OUTDIR [ROUTER_HOST_OR_IP ...]}
shift
command -v openssl >/dev/null 2>&1 || { echo "error: openssl is not on PATH" >&2; exit 2; }
mkdir -p "$out"
sans="DNS:localhost,IP:127.0.0.1"
for h in "$@"; do
  case $h in
    *:*) sans="$sans,IP:$h" ;;        # IPv6 address
    *[!0-9.]*) sans="$sans,DNS:$h" ;; # host name
    *) sans="$sans,IP:$h" ;;          # IPv4 address
  esac
done
ec="-newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes"
# shellcheck disable=SC2086  # $ec is a list of options
openssl req -x509 $ec -keyout "$out/ca-key.pem" -out "$out/ca.pem" -days 365 \
  -subj "/CN=up2speed example CA" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
# shellcheck disable=SC2086
openssl req $ec -keyout "$out/router-key.pem" -out "$out/router.csr" -subj "/CN=up2speed-router" 2>/dev/null
printf 'subjectAltName=%s\nbasicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth\n' \
  "$sans" >"$out/router.ext"
openssl x509 -req -in "$out/router.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" -CAcreateserial \
  -out "$out/router.pem" -days 365 -extfile "$out/router.ext" 2>/dev/null
rm -f "$out/router.csr" "$out/router.ext" "$out/ca.srl"
chmod 600 "$out/ca-key.pem" "$out/router-key.pem"
echo "wrote $out/ca.pem $out/router.pem $out/router-key.pem $out/ca-key.pem (router names: $sans)"
