#!/bin/sh
# A certificate authority and a router certificate for runs across hosts over TLS.
#
#   config/zenoh/make-tls.sh [OUTDIR] HOST [HOST...]
#
# HOST: each address or DNS name the clients will use in their tls/HOST:7447 endpoint (the
# certificate must name it). OUTDIR defaults to config/zenoh/tls, where router-tls-auth.json5
# and client-tls-auth.json5 look. Writes ca.pem (give it to every client), ca.key (keep it
# off the network), router.pem and router.key (the router's), and a .gitignore so that none
# of them is committed. Needs openssl. Used as is by tests/test_security.py.
set -eu
out=config/zenoh/tls
case ${1:-} in
  */*|.*) out=$1; shift ;;
esac
if [ $# -lt 1 ]; then
  echo "usage: $0 [OUTDIR] HOST [HOST...]" >&2
  exit 2
fi
san=""
for h in "$@"; do
  case $h in
    *:*) e="IP:$h" ;;           # IPv6
    *[!0-9.]*) e="DNS:$h" ;;    # a name
    *) e="IP:$h" ;;             # IPv4
  esac
  san="${san:+$san,}$e"
done
mkdir -p "$out"
chmod 700 "$out"
echo '*' > "$out/.gitignore"
openssl req -x509 -newkey rsa:2048 -nodes -days 365 -subj "/CN=ncs-cosim CA" \
  -keyout "$out/ca.key" -out "$out/ca.pem" 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=ncs-router" \
  -keyout "$out/router.key" -out "$out/router.csr" 2>/dev/null
printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n' \
  "$san" > "$out/router.ext"
openssl x509 -req -days 365 -in "$out/router.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
  -CAcreateserial -out "$out/router.pem" -extfile "$out/router.ext" 2>/dev/null
rm -f "$out/router.csr" "$out/router.ext" "$out/ca.srl"
chmod 600 "$out/ca.key" "$out/router.key"
echo "made $out/ca.pem and $out/router.pem for $san"
