#!/usr/bin/env bash
# Fleet PKI for Zenoh mTLS (openssl). Every identity is an ECDSA P-256 key and a certificate
# signed by the fleet CA; the certificate's common name is the identity the routers' access
# control matches (`exo-router acl`).
#
#   deploy/pki/issue.sh ca      DIR                 fleet CA: DIR/ca.pem, DIR/ca.key (keep offline)
#   deploy/pki/issue.sh router  DIR NAME [SAN ...]  a router's server+client cert (SAN: DNS:host, IP:addr)
#   deploy/pki/issue.sh device  DIR ID              a device's client cert (CN = device id)
#   deploy/pki/issue.sh cloud   DIR NAME            the cloud service's client cert
#   deploy/pki/issue.sh client  DIR NAME            any other client (an analyst)
#
# Output for NAME: DIR/NAME.pem (certificate), DIR/NAME.key (private key, mode 0600).
# Rotation: issue a new cert for the same NAME (the old one stays valid until it expires or the
# CA is replaced); see deploy/README.md.
set -euo pipefail

DAYS_CA=${DAYS_CA:-3650}
DAYS=${DAYS:-825}

die() { echo "issue.sh: $*" >&2; exit 2; }
command -v openssl >/dev/null || die "openssl not found"

kind=${1:-}; dir=${2:-}
[[ -n "$kind" && -n "$dir" ]] || die "usage: issue.sh ca|router|device|cloud|client DIR [NAME] [SAN ...]"
mkdir -p "$dir"
umask 077

newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; chmod 600 "$1"; }

case "$kind" in
  ca)
    [[ -e "$dir/ca.pem" ]] && die "$dir/ca.pem exists (refusing to replace the fleet CA)"
    newkey "$dir/ca.key"
    openssl req -x509 -new -key "$dir/ca.key" -sha256 -days "$DAYS_CA" -subj "/CN=exo fleet CA" \
      -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
      -out "$dir/ca.pem"
    echo "fleet CA: $dir/ca.pem (key $dir/ca.key)"
    ;;
  router|device|cloud|client)
    name=${3:-}; [[ -n "$name" ]] || die "$kind needs a NAME"
    [[ "$name" =~ ^[A-Za-z0-9._-]{1,64}$ ]] || die "NAME must be 1-64 of [A-Za-z0-9._-]"
    [[ -f "$dir/ca.pem" && -f "$dir/ca.key" ]] || die "no fleet CA in $dir (issue.sh ca $dir first)"
    shift 3
    sans=("DNS:$name")
    if [[ "$kind" == router ]]; then sans+=("$@"); fi
    eku="clientAuth"; [[ "$kind" == router ]] && eku="serverAuth,clientAuth"
    ext=$(mktemp); trap 'rm -f "$ext" "$dir/$name.csr"' EXIT
    {
      echo "basicConstraints=critical,CA:FALSE"
      echo "keyUsage=critical,digitalSignature"
      echo "extendedKeyUsage=$eku"
      echo "subjectAltName=$(IFS=,; echo "${sans[*]}")"
    } > "$ext"
    newkey "$dir/$name.key"
    openssl req -new -key "$dir/$name.key" -subj "/CN=$name" -out "$dir/$name.csr"
    openssl x509 -req -in "$dir/$name.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -CAcreateserial \
      -days "$DAYS" -sha256 -extfile "$ext" -out "$dir/$name.pem" 2>/dev/null
    chmod 644 "$dir/$name.pem"
    echo "$kind $name: $dir/$name.pem (key $dir/$name.key, SAN ${sans[*]})"
    ;;
  *) die "unknown kind '$kind' (ca, router, device, cloud, client)";;
esac
