#!/usr/bin/env bash
# Make the TLS certificates and passwords for one car and one laptop, and write the
# Zenoh configs that use them (from deploy/templates/).
#
#   deploy/make-certs.sh --car-address 192.168.1.50            # writes into deploy/
#   deploy/make-certs.sh --dir /tmp/x --car-address 127.0.0.1  # somewhere else
#
# Writes, under DIR (default: the directory holding this script):
#   secrets/ca/ca.key ca.pem                       the CA: keep ca.key on the laptop, offline
#   secrets/car/ca.pem car.pem car.key usrpwd.txt  copy to the car
#   secrets/laptop/ca.pem laptop.pem laptop.key    stays on the laptop
#   car.json5 bridge.json5                         the car's configs (the actor's password is in car.json5)
#   laptop.json5                                   the laptop's config (the learner's password)
# Passwords are fresh random hex; nothing secret is ever committed (deploy/.gitignore).
# Refuses to overwrite existing secrets unless --force is given.
set -euo pipefail

here="$(cd "$(dirname "$0")" && pwd)"
dir="" fleet="lab" car="car1" address="" port=7448 local_port=7447 namespace="" days=825 force=0

usage() {
  sed -n '2,20p' "$0" | grep '^#' | sed 's/^# \{0,1\}//'
  cat <<USAGE
options:
  --car-address ADDR   the car's IP or DNS name on the WiFi (required; goes into its certificate)
  --dir DIR            where to write (default: $here)
  --fleet NAME         key prefix viable/<fleet>/<car>/ (default: $fleet)
  --car NAME           the car's id, its certificate's CN (default: $car)
  --port N             the bridge's TLS port for the laptop (default: $port)
  --local-port N       the bridge's loopback port for the actor (default: $local_port)
  --namespace NS       the bridge's ROS namespace, e.g. car1 (default: none, keys are scan, drive, ...)
  --days N             certificate lifetime (default: $days)
  --force              overwrite existing secrets
USAGE
}

die() { echo "make-certs.sh: error: $*" >&2; exit 2; }

while [ $# -gt 0 ]; do
  case "$1" in
    --dir) dir="${2:?}"; shift 2 ;;
    --fleet) fleet="${2:?}"; shift 2 ;;
    --car) car="${2:?}"; shift 2 ;;
    --car-address) address="${2:?}"; shift 2 ;;
    --port) port="${2:?}"; shift 2 ;;
    --local-port) local_port="${2:?}"; shift 2 ;;
    --namespace) namespace="${2#/}"; shift 2 ;;
    --days) days="${2:?}"; shift 2 ;;
    --force) force=1; shift ;;
    -h|--help) usage; exit 0 ;;
    *) die "unknown option $1 (see --help)" ;;
  esac
done

[ -n "$address" ] || die "--car-address is required (the car's IP or DNS name on the WiFi)"
for name in "$fleet" "$car"; do
  [[ "$name" =~ ^[A-Za-z0-9_-]+$ ]] || die "fleet and car ids may hold only letters, digits, _ and -: '$name'"
done
[ -z "$namespace" ] || [[ "$namespace" =~ ^[A-Za-z0-9_/-]+$ ]] || die "bad --namespace '$namespace'"
[[ "$port" =~ ^[0-9]+$ && "$local_port" =~ ^[0-9]+$ ]] || die "ports must be numbers"
command -v openssl >/dev/null || die "openssl is not installed"

# Paths inside the configs: relative to the repository root when writing into deploy/
# (the commands and the systemd units run from the repository root), else absolute.
if [ -z "$dir" ]; then
  dir="$here"; ref="deploy"
else
  mkdir -p "$dir"; dir="$(cd "$dir" && pwd)"; ref="$dir"
fi
sec="$dir/secrets"
if [ -e "$sec/ca/ca.key" ] && [ "$force" != 1 ]; then
  die "$sec already holds a CA; pass --force to replace every certificate and password"
fi
mkdir -p "$sec/ca" "$sec/car" "$sec/laptop"
chmod 700 "$sec" "$sec/ca" "$sec/car" "$sec/laptop"
umask 077

if [[ "$address" =~ ^[0-9]+\.[0-9]+\.[0-9]+\.[0-9]+$ || "$address" == *:* ]]; then
  address_san="IP:$address"
else
  address_san="DNS:$address"
fi

# The CA (P-256 ECDSA; rustls, which Zenoh uses, accepts it).
openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
  -keyout "$sec/ca/ca.key" -out "$sec/ca/ca.pem" -days "$days" -subj "/CN=viable-ca-$fleet" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  2>/dev/null

# issue NAME CN SANS DEST: a leaf certificate signed by the CA, usable as server and client.
issue() {
  local name="$1" cn="$2" sans="$3" dest="$4" ext
  ext="$(mktemp)"
  printf 'basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=%s\n' "$sans" >"$ext"
  openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
    -keyout "$dest/$name.key" -out "$dest/$name.csr" -subj "/CN=$cn" 2>/dev/null
  openssl x509 -req -in "$dest/$name.csr" -CA "$sec/ca/ca.pem" -CAkey "$sec/ca/ca.key" \
    -CAcreateserial -out "$dest/$name.pem" -days "$days" -extfile "$ext" 2>/dev/null
  rm -f "$dest/$name.csr" "$ext"
}
# The car's certificate names the address the laptop dials; the laptop's names its role.
car_sans="DNS:$car,DNS:localhost,IP:127.0.0.1"
case ",$car_sans," in *",$address_san,"*) ;; *) car_sans="$address_san,$car_sans" ;; esac
issue car "$car" "$car_sans" "$sec/car"
issue laptop laptop "DNS:laptop" "$sec/laptop"
rm -f "$sec/ca/ca.srl"
cp "$sec/ca/ca.pem" "$sec/car/ca.pem"
cp "$sec/ca/ca.pem" "$sec/laptop/ca.pem"

actor_password="$(openssl rand -hex 24)"
learner_password="$(openssl rand -hex 24)"
printf 'actor:%s\nlearner:%s\n' "$actor_password" "$learner_password" >"$sec/car/usrpwd.txt"

ros_prefix=""
ros_namespace="/"
if [ -n "$namespace" ]; then ros_prefix="$namespace/"; ros_namespace="/$namespace"; fi

render() {  # TEMPLATE OUT
  sed -e "s|@FLEET@|$fleet|g" -e "s|@CAR@|$car|g" -e "s|@CAR_ADDRESS@|$address|g" \
      -e "s|@PORT@|$port|g" -e "s|@LOCAL_PORT@|$local_port|g" \
      -e "s|@ROS_PREFIX@|$ros_prefix|g" -e "s|@ROS_NAMESPACE@|$ros_namespace|g" \
      -e "s|@SECRETS@|$ref/secrets|g" \
      -e "s|@ACTOR_PASSWORD@|$actor_password|g" -e "s|@LEARNER_PASSWORD@|$learner_password|g" \
      "$1" >"$2"
}
render "$here/templates/bridge.json5" "$dir/bridge.json5"
render "$here/templates/car.json5" "$dir/car.json5"
render "$here/templates/laptop.json5" "$dir/laptop.json5"

echo "make-certs.sh: wrote $sec/{ca,car,laptop}/ and $dir/{bridge,car,laptop}.json5" >&2
echo "make-certs.sh: copy to the car: bridge.json5 car.json5 secrets/car/ (never secrets/ca/)" >&2
