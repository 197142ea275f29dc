#!/bin/sh
# Make a private certificate authority and a router certificate for the TLS configs.
#
#   configs/zenoh/make-certs.sh [DIR [NAME...]]
#
# DIR (default configs/zenoh/certs) gets ca.pem (give it to every node), ca.key (keep it
# private: it signs certificates), router.pem and router.key (for the router only).
# NAMEs are the router's host names and IP addresses the nodes connect to (default:
# localhost 127.0.0.1); a node checks that the name in its tls/NAME:PORT endpoint is one.
# Needs the openssl command. Existing files in DIR are replaced.
set -eu
dir=${1:-configs/zenoh/certs}
[ $# -gt 0 ] && shift
[ $# -gt 0 ] || set -- localhost 127.0.0.1
san=""
for n in "$@"; do
    case $n in
        *[!0-9.]*) case $n in *:*) kind=IP ;; *) kind=DNS ;; esac ;;
        *) kind=IP ;;
    esac
    san="${san:+$san,}$kind:$n"
done
mkdir -p "$dir"
cd "$dir"
umask 077
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 825 \
    -subj "/CN=lmsim private CA" -keyout ca.key -out ca.pem \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
    -subj "/CN=lmsim-router" -keyout router.key -out router.csr 2>/dev/null
printf 'basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth\nsubjectAltName=%s\n' \
    "$san" > router.ext
openssl x509 -req -in router.csr -CA ca.pem -CAkey ca.key -CAcreateserial -days 825 \
    -extfile router.ext -out router.pem 2>/dev/null
rm -f router.csr router.ext ca.srl
chmod 644 ca.pem router.pem
echo "wrote $dir: ca.pem ca.key router.pem router.key (router names: $san)"
