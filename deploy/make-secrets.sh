#!/bin/sh
# Random passwords for the secure router's three roles, and the router's credentials file:
#   deploy/make-secrets.sh OUT_DIR        (default deploy/secrets; keep it outside version control)
# Writes OUT_DIR/{worker,trainer,observer}-password (one password each, for DEEPSIMHO_ZENOH_PASSWORD_FILE)
# and OUT_DIR/zenoh-credentials.txt ("user:password" per line, the router's dictionary_file).
set -eu
out="${1:-deploy/secrets}"
mkdir -p "$out"
chmod 700 "$out"
umask 077
: > "$out/zenoh-credentials.txt"
for user in worker trainer observer; do
  pw=$(python3 -c 'import secrets; print(secrets.token_urlsafe(24))')
  printf '%s\n' "$pw" > "$out/$user-password"
  printf '%s:%s\n' "$user" "$pw" >> "$out/zenoh-credentials.txt"
done
echo "wrote $out/zenoh-credentials.txt and $out/{worker,trainer,observer}-password"
