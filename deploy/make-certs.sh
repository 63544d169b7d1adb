#!/usr/bin/env bash
# Make a private certificate authority, host certificates and passwords for a split-host
# Intelligent Instrument deployment (router, ground, edge) with openssl.
#
# Usage:
#   deploy/make-certs.sh [-d DAYS] OUTDIR [router=SAN,...] [ground=SAN,...] [edge=SAN,...]
#
#   OUTDIR          directory to write into (created, mode 0700)
#   HOST=SAN,...    extra subject alternative names for HOST (router, ground or edge): DNS names
#                   and IP addresses, comma separated, e.g. router=ground.lab.example,10.0.0.1.
#                   localhost and 127.0.0.1 are always included.  The router's names must cover
#                   every name or address the clients put in their connect endpoint (tls/NAME:PORT),
#                   because the clients verify the router's name.
#   -d DAYS         validity of new certificates in days (default 825)
#
# Writes (PEM, keys PKCS#8, mode 0600):
#   ca.pem ca-key.pem                  the private CA (keep ca-key.pem off the hosts)
#   router.pem router-key.pem          CN=ii-router
#   ground.pem ground-key.pem          CN=ii-ground   (the router's access control keys on it)
#   edge.pem edge-key.pem              CN=ii-edge     (the router's access control keys on it)
#   router.password ground.password edge.password
#                                      random passwords of zenoh's user/password authentication
#                                      (users router, ground, edge; router's is used to mesh)
#   users.txt                          the router's user:password dictionary of those users
#
# Idempotent: an existing CA and existing passwords are kept; a host certificate is kept when it
# still verifies against the CA, has the requested names and is valid for at least 30 more days
# (a third of -d DAYS if that is shorter);
# otherwise it is issued again.  Run it again with new names to re-issue only what changed.
set -euo pipefail

OPENSSL=${OPENSSL:-openssl}
DAYS=825
HOSTS=(router ground edge)

usage() {
    sed -n '2,/^set -euo/p' "$0" | sed -e '$d' -e 's/^# \{0,1\}//' >&2
    exit 2
}

while getopts ":d:h" opt; do
    case $opt in
        d) DAYS=$OPTARG ;;
        h) usage ;;
        *) echo "make-certs.sh: unknown option -$OPTARG" >&2; usage ;;
    esac
done
shift $((OPTIND - 1))
[[ $# -ge 1 ]] || usage
[[ $DAYS =~ ^[0-9]+$ && $DAYS -gt 0 ]] || { echo "make-certs.sh: -d DAYS must be a positive integer, got '$DAYS'" >&2; exit 2; }
OUT=$1
shift

declare -A EXTRA=()
for arg in "$@"; do
    host=${arg%%=*}
    [[ $arg == *=* ]] || { echo "make-certs.sh: expected HOST=SAN,..., got '$arg'" >&2; exit 2; }
    case $host in
        router|ground|edge) ;;
        *) echo "make-certs.sh: unknown host '$host' in '$arg' (expected router, ground or edge)" >&2; exit 2 ;;
    esac
    EXTRA[$host]="${EXTRA[$host]:+${EXTRA[$host]},}${arg#*=}"
done

# "a,b,10.0.0.1" -> "DNS:localhost,IP:127.0.0.1,DNS:a,DNS:b,IP:10.0.0.1" (deduplicated, in order)
san_list() {
    local names="localhost,127.0.0.1${1:+,$1}" item out="" seen=","
    IFS=',' read -r -a items <<<"$names"
    for item in "${items[@]}"; do
        item=${item// /}
        [[ -n $item ]] || continue
        if [[ $item =~ ^[0-9]+\.[0-9]+\.[0-9]+\.[0-9]+$ || $item == *:* ]]; then
            entry="IP:$item"
        elif [[ $item =~ ^[A-Za-z0-9*]([A-Za-z0-9.-]*[A-Za-z0-9])?$ ]]; then
            entry="DNS:$item"
        else
            echo "make-certs.sh: '$item' is neither a DNS name nor an IP address" >&2
            exit 2
        fi
        [[ $seen == *",$entry,"* ]] && continue
        seen="$seen$entry,"
        out="${out:+$out,}$entry"
    done
    printf '%s' "$out"
}

# re-issue a certificate that expires within 30 days (or a third of its validity if shorter)
RENEW_S=$((30 * 86400))
(( DAYS * 86400 / 3 < RENEW_S )) && RENEW_S=$((DAYS * 86400 / 3))

umask 077
mkdir -p "$OUT"
chmod 700 "$OUT"
cd "$OUT"

# --- the private CA -------------------------------------------------------------------------
if [[ -s ca.pem && -s ca-key.pem ]]; then
    echo "CA: keeping $OUT/ca.pem"
else
    "$OPENSSL" genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out ca-key.pem 2>/dev/null
    "$OPENSSL" req -x509 -new -key ca-key.pem -sha256 -days 3650 \
        -subj "/O=Intelligent Instrument/CN=Intelligent Instrument private CA $("$OPENSSL" rand -hex 4)" \
        -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -addext "subjectKeyIdentifier=hash" \
        -out ca.pem
    # A new CA invalidates every host certificate signed by an older one.
    rm -f router.pem ground.pem edge.pem
    echo "CA: made $OUT/ca.pem"
fi

# --- host certificates ------------------------------------------------------------------------
cert_ok() { # host sans -> 0 when the existing certificate can be kept
    local host=$1 sans=$2 have
    [[ -s $host.pem && -s $host-key.pem ]] || return 1
    "$OPENSSL" verify -CAfile ca.pem "$host.pem" >/dev/null 2>&1 || return 1
    "$OPENSSL" x509 -in "$host.pem" -noout -checkend "$RENEW_S" >/dev/null 2>&1 || return 1
    [[ -s $host.san && $(cat "$host.san") == "$sans" ]] || return 1
    # the key must belong to the certificate
    have=$("$OPENSSL" x509 -in "$host.pem" -noout -pubkey)
    [[ $have == "$("$OPENSSL" pkey -in "$host-key.pem" -pubout)" ]] || return 1
}

for host in "${HOSTS[@]}"; do
    sans=$(san_list "${EXTRA[$host]:-}")
    if cert_ok "$host" "$sans"; then
        echo "$host: keeping $OUT/$host.pem ($sans)"
        continue
    fi
    [[ -s $host-key.pem ]] || "$OPENSSL" genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 \
        -out "$host-key.pem" 2>/dev/null
    ext=$(mktemp)
    trap 'rm -f "$ext"' EXIT
    cat >"$ext" <<EOF
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$sans
subjectKeyIdentifier=hash
authorityKeyIdentifier=keyid
EOF
    "$OPENSSL" req -new -key "$host-key.pem" -subj "/O=Intelligent Instrument/CN=ii-$host" \
        -out "$host.csr"
    "$OPENSSL" x509 -req -in "$host.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial \
        -days "$DAYS" -sha256 -extfile "$ext" -out "$host.pem" 2>/dev/null
    rm -f "$host.csr" "$ext"
    printf '%s' "$sans" >"$host.san"
    echo "$host: issued $OUT/$host.pem CN=ii-$host ($sans)"
done

# --- passwords for zenoh's user/password authentication ------------------------------------------
for role in router ground edge; do
    if [[ -s $role.password ]]; then
        echo "$role: keeping $OUT/$role.password"
    else
        "$OPENSSL" rand -hex 24 >"$role.password"
        echo "$role: made $OUT/$role.password"
    fi
done
{
    for role in router ground edge; do
        printf '%s:%s\n' "$role" "$(tr -d '\n' <"$role.password")"
    done
} >users.txt.new
mv users.txt.new users.txt
chmod 600 ./*.pem ./*.password users.txt
