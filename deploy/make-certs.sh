#!/bin/sh
# Make a test certificate authority and the certificates of one salat cell (TLS + mTLS).
#
#   deploy/make-certs.sh [OUT_DIR] [ROUTER_NAME...]
#
# OUT_DIR (default deploy/certs) receives:
#   ca.pem, ca-key.pem             the test CA (self-signed, 10 years)
#   router.pem, router-key.pem     the router's server certificate; its subjectAltName lists
#                                  localhost, 127.0.0.1 and every ROUTER_NAME (default:
#                                  "router", the compose service name)
#   <role>.pem, <role>-key.pem     one client certificate per role, CN = the role name:
#                                  server, robot, teleop, ops (the router's access control
#                                  matches the CN together with the user name)
#
# Keys are ECDSA P-256 in PKCS#8 PEM (what Zenoh's rustls reads). These are TEST
# certificates: for a real cell, keep the CA key off the machines, or use your site's PKI
# with the same file names. Existing files are overwritten. Needs openssl (Debian: openssl).
set -eu

OUT=${1:-deploy/certs}
[ $# -gt 0 ] && shift
NAMES=${*:-router}
DAYS=3650
ROLES="server robot teleop ops"

command -v openssl >/dev/null || { echo "make-certs.sh: openssl not found (apt-get install openssl)" >&2; exit 1; }
mkdir -p "$OUT"
umask 077
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

# sign NAME CN EXTFILE: a certificate for key $OUT/NAME-key.pem signed by the CA.
sign() {
    key "$OUT/$1-key.pem"
    openssl req -new -key "$OUT/$1-key.pem" -subj "/O=salat test cell/CN=$2" -out "$tmp/$1.csr"
    openssl x509 -req -in "$tmp/$1.csr" -CA "$OUT/ca.pem" -CAkey "$OUT/ca-key.pem" \
        -CAcreateserial -CAserial "$tmp/ca.srl" -days "$DAYS" -sha256 \
        -extfile "$3" -out "$OUT/$1.pem" 2>/dev/null
}

key "$OUT/ca-key.pem"
openssl req -x509 -new -key "$OUT/ca-key.pem" -subj "/O=salat test cell/CN=salat test CA" \
    -days "$DAYS" -sha256 -out "$OUT/ca.pem" \
    -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign"

san="DNS:localhost,IP:127.0.0.1"
for n in $NAMES; do san="$san,DNS:$n"; done
cat > "$tmp/router.ext" <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san
EXT
sign router router "$tmp/router.ext"

cat > "$tmp/client.ext" <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth
EXT
for role in $ROLES; do
    sign "$role" "$role" "$tmp/client.ext"
done

# Certificates are public; keys stay readable by their owner only (umask 077 above).
chmod 644 "$OUT"/*.pem
chmod 600 "$OUT"/*-key.pem
echo "make-certs.sh: CA, router ($san) and $ROLES certificates in $OUT"
