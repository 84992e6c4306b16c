#!/bin/sh
# A throwaway certificate authority and the certificates of deploy/zenoh/router-tls.json5, for
# trying TLS/mTLS out (use your site's CA in production).
#
#   deploy/zenoh/make-certs.sh [OUTDIR] [CLIENT_NAME...]
#
# OUTDIR (default ./tls) receives:
#   ca.pem, ca.key              the CA (keep ca.key away from the hosts)
#   router.pem, router.key      the router's server certificate, CN router
#   <name>.pem, <name>.key      one client certificate per name (default: master worker status),
#                               CN <name>, for mTLS (enable_mtls: true)
# Every certificate's subjectAltName holds localhost and 127.0.0.1; the router's also holds the
# names in ROUTER_HOSTS (space separated, e.g. ROUTER_HOSTS="router.example.org 10.0.0.5"), since
# a client checks the name it connects to (tls/<name>:7447) against it. Keys are EC P-256.
set -eu

OUT=${1:-tls}
[ $# -gt 0 ] && shift
[ $# -gt 0 ] || set -- master worker status
DAYS=${DAYS:-365}
OPENSSL=${OPENSSL:-openssl}

mkdir -p "$OUT"
cd "$OUT"
umask 077

san_of() {  # subjectAltName value for localhost, 127.0.0.1 and the names given
    san="DNS:localhost,IP:127.0.0.1"
    for h in "$@"; do
        case "$h" in
            *[!0-9.]*) case "$h" in *:*) san="$san,IP:$h" ;; *) san="$san,DNS:$h" ;; esac ;;
            *) san="$san,IP:$h" ;;
        esac
    done
    printf '%s' "$san"
}

# issue NAME USAGE SAN: NAME.key and NAME.pem signed by the CA
issue() {
    name=$1 usage=$2 san=$3
    "$OPENSSL" req -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
        -keyout "$name.key" -out "$name.csr" -subj "/CN=$name" 2>/dev/null
    printf '%s\n' \
        "basicConstraints=critical,CA:FALSE" \
        "keyUsage=critical,digitalSignature" \
        "extendedKeyUsage=$usage" \
        "subjectAltName=$san" > "$name.ext"
    "$OPENSSL" x509 -req -in "$name.csr" -CA ca.pem -CAkey ca.key -CAcreateserial \
        -days "$DAYS" -sha256 -extfile "$name.ext" -out "$name.pem" 2>/dev/null
    rm -f "$name.csr" "$name.ext"
}

"$OPENSSL" req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
    -keyout ca.key -out ca.pem -days "$DAYS" -sha256 -subj "/CN=demewalk throwaway CA" \
    -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null

# shellcheck disable=SC2086  # ROUTER_HOSTS is a list
issue router serverAuth "$(san_of ${ROUTER_HOSTS:-})"
for client in "$@"; do
    issue "$client" clientAuth "$(san_of)"
done
rm -f ca.srl
chmod 0644 ./*.pem
echo "certificates in $(pwd): ca.pem router.pem $(printf '%s.pem ' "$@")"
