#!/usr/bin/env bash
# Make a private certificate authority, certificates and passwords for a split-host
# Intelligent Instrument deployment (router, ground, and one edge identity per instrument) with
# openssl.
#
# Usage:
#   deploy/make-certs.sh [-d DAYS] OUTDIR [router=SAN,...] [ground=SAN,...] [edge=SAN,...]
#                        INSTRUMENT...
#
#   OUTDIR          directory to write into (created, mode 0700)
#   INSTRUMENT...   the instruments (1-56 characters of A-Z a-z 0-9 _ -): each one's edge gets
#                   its own certificate CN=ii-edge-INSTRUMENT and zenoh user edge-INSTRUMENT,
#                   which the router's access control binds to ii/INSTRUMENT/** alone.  The
#                   instruments of earlier runs (instruments.txt) are kept, so one new name
#                   adds one identity.
#   HOST=SAN,...    extra subject alternative names for HOST (router, ground, or edge: every
#                   edge): DNS names and IP addresses, comma separated, e.g.
#                   router=ground.lab.example,10.0.0.1.  localhost and 127.0.0.1 are always
#                   included.  The router's names must cover every name or address the clients
#                   put in their connect endpoint (tls/NAME:PORT), because they verify it.
#   -d DAYS         validity of new certificates in days (default 825)
#
# Writes (PEM, keys PKCS#8, mode 0600):
#   ca.pem ca-key.pem                  the private CA (keep ca-key.pem off the hosts)
#   router.pem router-key.pem          CN=ii-router
#   ground.pem ground-key.pem          CN=ii-ground   (the router's access control keys on it)
#   submitter.pem submitter-key.pem    CN=ii-submitter (may ii submit and read the fleet)
#   reader.pem reader-key.pem          CN=ii-reader   (may only read the fleet: ii missions)
#   edge-NAME.pem edge-NAME-key.pem    CN=ii-edge-NAME, per instrument (likewise)
#   router.password ground.password submitter.password reader.password edge-NAME.password
#                                      random passwords of zenoh's user/password authentication
#                                      (users router, ground, edge-NAME; router's is used to mesh)
#   users.txt                          the router's user:password dictionary of those users
#   instruments.txt                    the instruments, one per line
#
# Idempotent: an existing CA and existing passwords are kept; a certificate is kept when it
# still verifies against the CA, has the requested names and is valid for at least 30 more days
# (a third of -d DAYS if that is shorter);
# otherwise it is issued again.  Run it again with new names to issue only what changed.
set -euo pipefail

OPENSSL=${OPENSSL:-openssl}
DAYS=825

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
NEW=()
for arg in "$@"; do
    if [[ $arg != *=* ]]; then
        [[ $arg =~ ^[A-Za-z0-9_-]{1,56}$ ]] || {
            echo "make-certs.sh: '$arg' is not an instrument name (1-56 characters of A-Z a-z 0-9 _ -) nor HOST=SAN,..." >&2
            exit 2
        }
        NEW+=("$arg")
        continue
    fi
    host=${arg%%=*}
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

# the instruments: those of earlier runs, then the new ones (each once, in order)
INSTRUMENTS=()
if [[ -s instruments.txt ]]; then
    while IFS= read -r name; do
        [[ -n $name ]] && INSTRUMENTS+=("$name")
    done <instruments.txt
fi
for name in "${NEW[@]}"; do
    [[ " ${INSTRUMENTS[*]} " == *" $name "* ]] || INSTRUMENTS+=("$name")
done
if [[ ${#INSTRUMENTS[@]} -eq 0 ]]; then
    echo "make-certs.sh: name at least one instrument (e.g. lab1): each instrument's edge gets its own certificate and user" >&2
    exit 2
fi
printf '%s\n' "${INSTRUMENTS[@]}" >instruments.txt.new
mv instruments.txt.new instruments.txt
HOSTS=(router ground submitter reader)
for name in "${INSTRUMENTS[@]}"; do
    HOSTS+=("edge-$name")
done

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
    for host in "${HOSTS[@]}"; do rm -f "$host.pem"; done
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
    sans=$(san_list "${EXTRA[${host%%-*}]:-}")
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
for role in "${HOSTS[@]}"; do
    if [[ -s $role.password ]]; then
        echo "$role: keeping $OUT/$role.password"
    else
        "$OPENSSL" rand -hex 24 >"$role.password"
        echo "$role: made $OUT/$role.password"
    fi
done
{
    for role in "${HOSTS[@]}"; do
        printf '%s:%s\n' "$role" "$(tr -d '\n' <"$role.password")"
    done
} >users.txt.new
mv users.txt.new users.txt
chmod 600 ./*.pem ./*.password users.txt
