#!/usr/bin/env bash
# make-test-certs.sh OUTDIR [NAME ...]      (NAME: an agent id, a --group name or an operator name)
#
# TEST CERTIFICATES ONLY. Makes a throw-away certificate authority and, signed by it:
#   router.pem / router-key.pem   server (and client) cert of the Zenoh router, CN=router,
#                                 SAN localhost + 127.0.0.1 (+ $ROUTER_SANS, e.g.
#                                 ROUTER_SANS="DNS:router.lan,IP:10.0.0.5")
#   host.pem / host-key.pem       client cert of the corridor host, CN=host
#   <id>.pem / <id>-key.pem       client cert of each agent, CN=<id> (default ids r1..r6); an
#                                 operator (make_acl.py --operators NAME) is one more NAME here:
#                                 the router's ACL matches the common name, whatever the role
#   ca.pem                        the CA certificate every node trusts (root_ca_certificate)
#
# Re-running with the same OUTDIR keeps the CA and every certificate already there and makes only
# the missing ones: that is how an agent is added (`make-test-certs.sh OUTDIR r7`).
#
# The CA key (ca-key.pem) stays in OUTDIR unencrypted: anyone holding it can mint an agent
# identity. That is fine for tests and a lab; for a real fleet use your organisation's PKI, keep
# the CA key offline, and give each machine only its own key. Validity: $DAYS days (default 30).
set -euo pipefail

if [[ $# -lt 1 || "$1" == "-h" || "$1" == "--help" ]]; then
    echo "usage: $0 OUTDIR [NAME ...]   (agent, group or operator names; test certificates only)" >&2
    exit 2
fi
command -v openssl >/dev/null || { echo "$0: openssl not found" >&2; exit 2; }

out="$1"
shift
agents=("$@")
if [[ ${#agents[@]} -eq 0 ]]; then
    agents=(r1 r2 r3 r4 r5 r6)
fi
days="${DAYS:-30}"
for id in "${agents[@]}"; do
    if [[ ! "$id" =~ ^[A-Za-z0-9_.-]{1,64}$ ]]; then
        echo "$0: invalid agent id '$id': use 1-64 of A-Z a-z 0-9 _ . -" >&2
        exit 2
    fi
    if [[ "$id" == "host" || "$id" == "router" || "$id" == "ca" ]]; then
        echo "$0: agent id '$id' is reserved" >&2
        exit 2
    fi
done

mkdir -p "$out"
cd "$out"
umask 077
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

newkey() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

# The certificate authority (kept if it is already there).
if [[ ! -f ca.pem || ! -f ca-key.pem ]]; then
    newkey ca-key.pem
    openssl req -x509 -new -key ca-key.pem -sha256 -days "$days" -subj "/CN=corridor test CA" \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -out ca.pem
fi

# sign NAME CN EXTENDED_KEY_USAGE SUBJECT_ALT_NAMES
sign() {
    local name="$1" cn="$2" eku="$3" san="$4"
    if [[ -f "$name.pem" && -f "$name-key.pem" ]]; then
        return 0
    fi
    newkey "$name-key.pem"
    openssl req -new -key "$name-key.pem" -subj "/CN=$cn" -out "$tmp/$name.csr"
    {
        echo "basicConstraints=critical,CA:FALSE"
        echo "keyUsage=critical,digitalSignature,keyEncipherment"
        echo "extendedKeyUsage=$eku"
        echo "subjectAltName=$san"
    } >"$tmp/$name.ext"
    openssl x509 -req -in "$tmp/$name.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial \
        -days "$days" -sha256 -extfile "$tmp/$name.ext" -out "$name.pem" 2>/dev/null
}

router_san="DNS:localhost,IP:127.0.0.1,IP:::1"
if [[ -n "${ROUTER_SANS:-}" ]]; then
    router_san="$router_san,$ROUTER_SANS"
fi
sign router router "serverAuth,clientAuth" "$router_san"
sign host host "clientAuth" "DNS:host"
for id in "${agents[@]}"; do
    sign "$id" "$id" "clientAuth" "DNS:$id"
done
rm -f ca.srl
chmod 644 ./*.pem
chmod 600 ./*-key.pem
echo "test certificates for router, host, ${agents[*]} in $out (TEST ONLY)" >&2
